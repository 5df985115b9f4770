"""Identification of the throttle body, the seed's section 2, on the emulated throttle.

Open loop, a zero-mean excitation drifts the plate to a stop, so every experiment runs closed
loop, on the ECU's own position loop with a temporary calibration (``SERVO``): no shaper (the
setpoint is the reference, so the integrator always integrates; the shaped reference would hold
it while the reference moves), no dynamic feed-forward, and the PID's zeros at 5 Hz instead
of on the poles of ``G_th``. That is a stiffer servo than the design's (proportional gain 19x,
integral 38x at the same 10 Hz crossover), so the plate follows slow ramps with little
stick-slip; it uses only the calibration's nominal ``gth_b`` and needs no identified model.
The measurements are what the ECU sees: both TPS through the calibration's sensor lines,
averaged, and the current sense.

* ``spring`` (seed Fig. 3): a quasi-static triangle 2 -> 80 -> 2 % at 60 %/s through
  limp-home, friction compensation and spring feed-forward off. The limp-home position
  ``x_lh`` is where the plate dwells on the ramp (the preload's notch holds it while the
  current crosses 2 Ic). On the samples moving steadily with the ramp the current is ``k (x -
  x_lh) + Ic sign(x - x_lh) + Fh sign(v)``: a least-squares fit of the spring rate ``k``, the
  preload ``Ic`` and the hysteresis half-width ``Fh`` (the friction while sliding: Fc plus
  the viscous share R v, 3 % of it at the ramp's speed).
* ``stribeck`` (Fig. 4): constant-velocity segments at 5 .. 200 %/s in both directions, the
  known spring (the calibration's: run ``spring`` first, as ``all`` does) subtracted: the
  friction current against velocity, and the breakaway current at each start from rest.
  Least squares of ``F(v) = sign(v) (Fc + (Fs - Fc) exp(-(v/vs)^2)) + R v``. What the data
  resolve, and what not, is in the JSON: Fc and the viscous slope R from the sliding
  segments, Fs from the breakaways. The plant's vs (0.7 %/s) is not resolvable: sliding
  slower than about 2 vs is unstable (the falling Stribeck curve is a negative damping far
  beyond the loop's), and a breakaway crosses 3 vs in well under one 1 ms sample. The
  fit gives an upper bound for vs; the calibration gets the bound's third (see
  ``VS_FROM_BOUND``), where the compensator's curve matters only within a few ticks of a
  reversal.
* ``frf``: the closed-loop multisine of the seed, with a slow triangle carrier (20 <-> 80 %
  at 60 %/s) under it, so the plate never stops and the friction is a constant on each
  stroke: between reversals the current-to-position response is the linear part alone
  (with the friction changing sign inside the window it was biased by up to a factor of 2
  in the 5 .. 50 Hz band). Cross-spectra with the reference as the instrument (Wellstead's
  closed-loop form, ``G = S_r,theta / S_r,u``) over one multisine period per stroke, the
  carrier's ramp removed, fitted to ``1/G = (s^2 + a1 s + a0) / b = J s^2 + R s + K`` with a
  relative error weighted toward 5 .. 50 Hz. In that band ``s^2`` dwarfs ``a1 s`` (< 8 %) and
  ``a0`` (< 3 %), so the FRF gives b (the inertia) well, a1 and a0 not: the fit takes
  ``K = a0/b`` and ``R = a1/b`` (current per % and per %/s, the same model in the units of
  eq. 1) from the quasi-static experiments, ``ff_spring_k_a_pct`` and the viscous slope of
  ``stribeck`` (``frf`` alone: from the calibration). The free three-parameter fit is
  reported beside it.
* ``all``: the three in that order, each using what the one before identified, and one
  calibration: spring feed-forward, friction compensator (Stribeck) and ``gth_*``, from which
  the ECU designs its PID by pole cancellation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.run.experiment import (
    IdentifyConfig,
    IdentifyFailed,
    Progress,
    entry,
    run_experiment,
    validate_runs,
)
from plant_emulator.etb.params import PLANT_PARAMS, EtbParams, etb_params

EXPERIMENTS = ("spring", "stribeck", "frf")
CHOICES = (*EXPERIMENTS, "all")
TICK = 1e-3

# ------------------------------------------------------------------ temporary servo
SERVO_BANDWIDTH_HZ = 10.0
SERVO_ZERO_HZ = 5.0  # the PID's zeros, as s^2 + A1 s + A0 with A0 = wz^2, A1 = 2 zeta wz
SERVO_ZETA = 0.8
_WZ = 2.0 * math.pi * SERVO_ZERO_HZ
SERVO: dict[str, Any] = {
    "shaper_enable": False, "ff_dynamic_enable": False, "pos_i_enable": True,
    "pos_bandwidth_hz": SERVO_BANDWIDTH_HZ,
    "gth_a1": round(2.0 * SERVO_ZETA * _WZ, 3), "gth_a0": round(_WZ * _WZ, 3),
}
NO_SPRING_FF = {"ff_spring_k_a_pct": 0.0, "ff_preload_a": 0.0}

# ------------------------------------------------------------------ spring experiment
SPRING_LO_PCT, SPRING_HI_PCT = 2.0, 80.0
SPRING_RATE_PCT_S = 60.0
# The ramp is run twice, at 60 and at 150 %/s: the friction on the steady samples is
# Fc sign(v) + R v, so the two speeds separate the viscous slope R from Fc. On long strokes at
# constant speed the loop has settled, where the Stribeck segments' speed changes leave a
# ringing servo that biases R (by +18 % on a 35 % heavier body).
SPRING_RATES_PCT_S = (SPRING_RATE_PCT_S, 150.0)
SPRING_HOLD_S = 0.5  # at the start: INIT -> RUN (20 ms), the plate goes to 2 % and settles
SPRING_TOP_S = 0.3
LH_BAND_PCT = 0.12  # samples this close to limp-home are left out of the fit (the notch)
SPRING_ACC_MAX = 300.0  # %/s^2: J a below 0.04 A (b ~ 7000 %/s^2/A)

# ------------------------------------------------------------------ Stribeck experiment
STRIBECK_LO_PCT = 12.0
STRIBECK_LEAD_S = 0.6  # from rest at STRIBECK_LEAD_PCT_S: the breakaway and its slip
STRIBECK_LEAD_PCT_S = 2.0  # slow: the current creeps up to the breakaway (~1 mA a tick)
# (speed %/s, segment s): every segment is long enough for the loop to settle (~50 ms)
STRIBECK_SEGMENTS = ((5.0, 0.3), (10.0, 0.25), (20.0, 0.25), (50.0, 0.25), (100.0, 0.4))
STRIBECK_ACC_PCT_S2 = 2000.0  # between segments: J a = 0.28 A while the speed changes
STRIBECK_HOLD_S = 0.5
STRIBECK_TOP_S = 0.4
SEGMENT_SKIP = 0.25  # the first 25 % of a segment (at least 40 ms) is the loop settling
STEADY_TOL = 0.1  # a segment's mean speed within 10 % of the commanded one
STEADY_HALF = 20  # samples each side of the velocity that must never stop in a segment
BREAK_DETECT_PCT = 0.15  # moved this far from rest (5 TPS counts): it broke away
BREAK_REST_PCT = 0.05  # ... and it still rested within this (2.3 sigma of the TPS noise)
BREAK_TREND_S = 0.04
VS_FROM_BOUND = 1.0 / 3.0  # the calibration's vs: a third of the data's upper bound

# ------------------------------------------------------------------ FRF experiment
FRF_LO_PCT, FRF_HI_PCT = 20.0, 80.0
FRF_CARRIER_PCT_S = 60.0  # one stroke = 1 s
FRF_STROKES = 5  # the first stroke starts from rest: 4 windows are averaged
FRF_PERIOD_S = 0.5  # multisine period = the analysis window: lines on multiples of 2 Hz
FRF_LINES_HZ = (4.0, 6.0, 8.0, 12.0, 16.0, 22.0, 30.0, 40.0, 50.0)
FRF_SKIP_S = 0.25  # after a reversal, before the window (the reversal's transient)
FRF_VEL_FRACTION = 0.5  # the multisine's plate velocity peaks at half the carrier's
FRF_BAND_HZ = (5.0, 50.0)  # the fit's weight: 1 inside, OUT_WEIGHT outside
FRF_OUT_WEIGHT = 0.1
FRF_HOLD_S = 0.5

TRACE_COLUMNS = ("t_ms", "ecu_state", "tps1_raw", "tps2_raw", "i_meas_a", "setpoint_pct")
STATE_RUN = 1


# ================================================================== true values
def true_values(p: EtbParams) -> dict[str, float]:
    """The plant's parameters in the calibration's units (A, % of travel, s), as
    ``firmware/etb/calibration.py`` derives its defaults: 100 % = ``p.travel_rad``."""
    pct = 100.0 / p.travel_rad  # % per rad
    return {
        "ff_spring_k_a_pct": p.spring_k / p.km / pct,
        "ff_preload_a": p.spring_preload / p.km,
        "ff_limp_home_pct": p.limp_home_pct,
        "friction_fc_a": p.coulomb / p.km,
        "friction_fs_a": p.static / p.km,
        "friction_vs_pct_s": p.stribeck_vel * pct,
        "viscous_a_pct_s": p.viscous / p.km / pct,
        "gth_b": p.km / p.inertia * pct,
        "gth_a1": p.viscous / p.inertia,
        "gth_a0": p.spring_k / p.inertia,
    }


def plant_params(icfg: IdentifyConfig) -> EtbParams:
    """The emulated plant's parameters (the truth the JSON compares with): the defaults under
    the plant file's values (``--plant``), which every experiment's run gets too."""
    return etb_params(PLANT_PARAMS.resolve(icfg.run_fields.get("plant") or {}))


# ================================================================== signals
def measured(tr: Mapping[str, np.ndarray], v: Mapping[str, Any]) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Position (% , both TPS through the calibration's lines, averaged) and current (A)."""
    p1 = (tr["tps1_raw"] - v["tps1_count_0"]) * 100.0 / (v["tps1_count_100"]
                                                          - v["tps1_count_0"])
    p2 = (tr["tps2_raw"] - v["tps2_count_0"]) * 100.0 / (v["tps2_count_100"]
                                                          - v["tps2_count_0"])
    return 0.5 * (p1 + p2), tr["i_meas_a"]


def slope(x: np.ndarray, half: int = 10) -> np.ndarray:
    """Velocity (%/s): least-squares slope over 2 half + 1 samples (ends: nan)."""
    k = np.arange(-half, half + 1) * TICK
    w = k / (k @ k)
    out = np.convolve(x, w[::-1], mode="same")
    out[:half] = np.nan
    out[-half:] = np.nan
    return out


def spring_current(x: np.ndarray, k: float, preload: float, lh: float) -> np.ndarray:
    d = x - lh
    return k * d + preload * np.sign(d)


def _run_mask(tr: Mapping[str, np.ndarray]) -> np.ndarray:
    return tr["ecu_state"] == STATE_RUN


# ================================================================== experiments
@dataclass
class Design:
    t_s: np.ndarray
    sp_pct: np.ndarray
    overrides: dict[str, Any]
    what: str
    meta: dict[str, Any] = field(default_factory=dict)


def _knots(points: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-tick setpoints from piecewise-linear knots (time s, setpoint %)."""
    t = np.array([p[0] for p in points])
    v = np.array([p[1] for p in points])
    n = int(round(t[-1] / TICK)) + 1
    ts = np.arange(n) * TICK
    return ts, np.interp(ts, t, v)


def spring_design(v: Mapping[str, Any]) -> Design:
    lo, hi = SPRING_LO_PCT, SPRING_HI_PCT
    knots = [(0.0, lo), (SPRING_HOLD_S, lo)]
    for rate in SPRING_RATES_PCT_S:
        t = knots[-1][0]
        t1 = t + (hi - lo) / rate
        t2 = t1 + SPRING_TOP_S
        t3 = t2 + (hi - lo) / rate
        knots += [(t1, hi), (t2, hi), (t3, lo), (t3 + SPRING_TOP_S, lo)]
    ts, sp = _knots(knots)
    ov = {**SERVO, **NO_SPRING_FF, "friction_mode": "off"}
    rates = " and ".join(f"{r:g}" for r in SPRING_RATES_PCT_S)
    return Design(ts, sp, ov, f"quasi-static ramp {lo:g} -> {hi:g} -> {lo:g} % at {rates} %/s "
                              "through limp-home, friction compensation and spring "
                              "feed-forward off",
                  {"lo_pct": lo, "hi_pct": hi, "rates_pct_s": SPRING_RATES_PCT_S})


def stribeck_design(v: Mapping[str, Any]) -> Design:
    """Up from STRIBECK_LO_PCT through the segments, slowest first, a hold, then down
    through the same segments; each sweep starts from rest at STRIBECK_LEAD_PCT_S, and the
    speed changes between segments at a constant acceleration (STRIBECK_ACC_PCT_S2: a step
    in speed would leave the loop's overshoot in the next segment)."""
    vel: list[np.ndarray] = [np.zeros(int(round(STRIBECK_HOLD_S / TICK)))]
    segments: list[dict[str, Any]] = []
    breakaways: list[dict[str, Any]] = []

    def now() -> float:
        return sum(len(q) for q in vel) * TICK

    for direction in (1.0, -1.0):
        breakaways.append({"t_s": now(), "dir": direction,
                           "search_s": STRIBECK_LEAD_S + STRIBECK_SEGMENTS[0][1]})
        v_prev = STRIBECK_LEAD_PCT_S
        vel.append(np.full(int(round(STRIBECK_LEAD_S / TICK)), direction * v_prev))
        for speed, dur in STRIBECK_SEGMENTS:
            n_tr = int(math.ceil((speed - v_prev) / STRIBECK_ACC_PCT_S2 / TICK))
            vel.append(direction * np.linspace(v_prev, speed, n_tr + 1)[1:])
            segments.append({"t0_s": now(), "t1_s": now() + dur, "v_pct_s": direction * speed})
            vel.append(np.full(int(round(dur / TICK)), direction * speed))
            v_prev = speed
        vel.append(np.zeros(int(round(STRIBECK_TOP_S / TICK))))
    vel.append(np.zeros(100))
    speed_sp = np.concatenate(vel)
    sp = STRIBECK_LO_PCT + np.concatenate([[0.0], np.cumsum(speed_sp[:-1]) * TICK])
    ts = np.arange(len(sp)) * TICK
    ov = {**SERVO, "friction_mode": "off"}
    lo, hi = float(sp.min()), float(sp.max())
    return Design(ts, sp, ov, f"constant-velocity segments {STRIBECK_SEGMENTS[0][0]:g} .. "
                              f"{STRIBECK_SEGMENTS[-1][0]:g} %/s up and down between "
                              f"{lo:.0f} and {hi:.0f} %, friction compensation off",
                  {"segments": segments, "breakaways": breakaways})


def servo_closed_loop(v: Mapping[str, Any], f_hz: np.ndarray) -> np.ndarray:
    """The temporary servo's nominal reference-to-position response at ``f_hz``, from the
    calibration's ``gth_*`` (the nominal model) and the PID the ECU designs for ``SERVO``
    (proportional and integral on the error, derivative on the measured velocity)."""
    from firmware.etb.calibration import design_pid

    d = design_pid({**v, **SERVO})
    s = 2j * np.pi * f_hz
    g = v["gth_b"] / (s * s + v["gth_a1"] * s + v["gth_a0"]) * np.exp(-1.5e-3 * s)
    c_e = d.kp_a_pct + d.ki_a_pct_s / s
    c_v = d.kd_a_pct_per_s * s / (1.0 + d.d_filter_tau_s * s)
    return c_e * g / (1.0 + (c_e + c_v) * g)


def frf_design(v: Mapping[str, Any]) -> Design:
    f = np.array(FRF_LINES_HZ)
    n_lines = len(f)
    phases = -np.pi * np.arange(1, n_lines + 1) * np.arange(n_lines) / n_lines  # Schroeder
    # equal plate velocity per line, the sum peaking at FRF_VEL_FRACTION of the carrier's
    tt = np.arange(0.0, FRF_PERIOD_S, 1e-4)
    vel = np.cos(2 * np.pi * f[:, None] * tt[None, :] + phases[:, None]).sum(axis=0)
    v_line = FRF_VEL_FRACTION * FRF_CARRIER_PCT_S / np.abs(vel).max()
    t_cl = servo_closed_loop(v, f)
    ref_amp = v_line / (2 * np.pi * f) / np.abs(t_cl)
    stroke = (FRF_HI_PCT - FRF_LO_PCT) / FRF_CARRIER_PCT_S
    t_end = FRF_HOLD_S + FRF_STROKES * stroke + 0.1
    n = int(round(t_end / TICK)) + 1
    ts = np.arange(n) * TICK
    ph = np.clip(ts - FRF_HOLD_S, 0.0, None) / stroke
    frac = ph % 2.0
    tri = np.where(frac < 1.0, FRF_LO_PCT + (FRF_HI_PCT - FRF_LO_PCT) * frac,
                   FRF_HI_PCT - (FRF_HI_PCT - FRF_LO_PCT) * (frac - 1.0))
    tri[ph >= FRF_STROKES] = FRF_LO_PCT if FRF_STROKES % 2 == 0 else FRF_HI_PCT
    fade = np.clip((ts - 0.2) / 0.3, 0.0, 1.0)  # the multisine fades in during the hold
    ms = (ref_amp[:, None] * np.cos(2 * np.pi * f[:, None] * ts[None, :]
                                    + phases[:, None])).sum(axis=0)
    sp = np.clip(tri + fade * ms, 0.0, 100.0)
    windows = [FRF_HOLD_S + j * stroke + FRF_SKIP_S for j in range(1, FRF_STROKES)]
    ov = {**SERVO, "friction_mode": "coulomb"}
    return Design(ts, sp, ov, f"closed-loop multisine {f[0]:g} .. {f[-1]:g} Hz ({n_lines} "
                              f"lines) on a {FRF_LO_PCT:g} <-> {FRF_HI_PCT:g} % triangle at "
                              f"{FRF_CARRIER_PCT_S:g} %/s, Coulomb compensation on",
                  {"lines_hz": f.tolist(), "ref_amp_pct": ref_amp.tolist(),
                   "plate_amp_pct": (v_line / (2 * np.pi * f)).tolist(),
                   "windows_s": windows, "window_s": FRF_PERIOD_S})


# ================================================================== fits
def fit_spring(tr: Mapping[str, np.ndarray], v: Mapping[str, Any], d: Design) -> dict:
    """Limp-home from where the plate dwells while the ramp goes on (the preload's notch
    holds it there while the current crosses 2 Ic), then least squares of ``k (x - x_lh) +
    Ic sign(x - x_lh) + Fh sign(v) + R v`` on the samples that move steadily with the ramp
    (speed within 10 % of the ramp's, acceleration below ``SPRING_ACC_MAX``: there the current
    is the spring's and the friction's alone, whatever the loop's transient). With ramps at
    two speeds ``Fh`` is the Coulomb friction and ``R`` the viscous slope; with one, ``R`` is
    not separable and ``Fh`` holds the viscous share at that speed."""
    x, i = measured(tr, v)
    vel = slope(x)
    acc = slope(vel, 20)
    rates = tuple(d.meta["rates_pct_s"])
    rate = min(rates)
    v_cmd = np.gradient(tr["setpoint_pct"], TICK)
    run = _run_mask(tr)
    asked = d.meta["hi_pct"] - d.meta["lo_pct"]
    if not run.any():
        raise IdentifyFailed("identify spring: the ECU never reached RUN")
    span = float(np.ptp(x[run]))
    if span < 0.5 * asked:
        raise IdentifyFailed(
            f"identify spring: the plate moved over {span:.1f} % of the ramp's {asked:g} % "
            "(stuck, current-limited or too stiff): no spring characteristic to fit")
    ramping = run & (np.abs(v_cmd) > 0.5 * rate)
    with np.errstate(invalid="ignore"):
        dwell = (ramping & (np.abs(vel) < 0.2 * rate) & (x > d.meta["lo_pct"] + 1.0)
                 & (x < min(d.meta["hi_pct"] - 1.0, 30.0)))
        steady = (ramping & (np.abs(vel - v_cmd) < 0.1 * np.abs(v_cmd))
                  & (np.abs(acc) < SPRING_ACC_MAX))
    if dwell.sum() < 10:
        raise IdentifyFailed("identify spring: the plate never dwelt at a limp-home notch on "
                             f"the ramp between {d.meta['lo_pct'] + 1:g} and 30 %: no preload "
                             "step to fit")
    lh = float(np.median(x[dwell]))
    dx = x[steady] - lh
    keep = np.abs(dx) > LH_BAND_PCT
    dx, im, vc = dx[keep], i[steady][keep], v_cmd[steady][keep]
    sv = np.sign(vc)
    n_lo, n_hi = int((dx < 0).sum()), int((dx > 0).sum())
    if n_hi < 100 or min((sv[dx > 0] > 0).sum(), (sv[dx > 0] < 0).sum()) < 20:
        raise IdentifyFailed("identify spring: too few samples moving steadily above limp-home "
                             f"in both directions ({n_hi}): the plate does not follow the ramp")
    two_speeds = len(set(rates)) > 1
    cols = [dx, np.sign(dx), sv] + ([vc] if two_speeds else [])
    a = np.column_stack(cols)
    sol, *_ = np.linalg.lstsq(a, im, rcond=None)
    r = im - a @ sol
    k, preload, half = (float(q) for q in sol[:3])
    visc = float(sol[3]) if two_speeds else None
    if not (k > 0 and preload >= 0 and half > 0):
        raise IdentifyFailed(f"identify spring: no physical fit (k {k:.4g} A/%, preload "
                             f"{preload:.4g} A, hysteresis {half:.4g} A)")
    return {"k_a_pct": k, "preload_a": preload, "limp_home_pct": lh, "half_width_a": half,
            "viscous_a_pct_s": visc, "rates_pct_s": list(rates),
            "residual_rms_a": float(np.sqrt(np.mean(r * r))), "samples": int(keep.sum()),
            "below_lh": n_lo, "above_lh": n_hi, "dwell_samples": int(dwell.sum()),
            "span_pct": span, "plot": {"x": x[run][::5], "i": i[run][::5]}}


def fit_stribeck(tr: Mapping[str, np.ndarray], v: Mapping[str, Any], d: Design) -> dict:
    x, i = measured(tr, v)
    run = _run_mask(tr)
    if not run.any():
        raise IdentifyFailed("identify stribeck: the ECU never reached RUN")
    k, pre, lh = v["ff_spring_k_a_pct"], v["ff_preload_a"], v["ff_limp_home_pct"]
    f_all = i - spring_current(x, k, pre, lh)
    t = tr["t_ms"] * 1e-3
    points, rejected = [], []
    for seg in d.meta["segments"]:
        dur = seg["t1_s"] - seg["t0_s"]
        a = seg["t0_s"] + max(SEGMENT_SKIP * dur, 0.04)
        m = run & (t >= a) & (t < seg["t1_s"] - 0.005)
        if m.sum() < 20:
            continue
        tt = t[m] - t[m].mean()
        vel = float((tt @ (x[m] - x[m].mean())) / (tt @ tt))
        inst = slope(x, STEADY_HALF)[m]  # noise sigma ~0.5 %/s: a stick shows as <= 0
        steady = (abs(vel - seg["v_pct_s"]) < STEADY_TOL * abs(seg["v_pct_s"])
                  and np.all(np.sign(inst[np.isfinite(inst)]) == np.sign(seg["v_pct_s"])))
        pt = {"v_cmd_pct_s": seg["v_pct_s"], "v_pct_s": vel, "f_a": float(f_all[m].mean()),
              "x_pct": float(x[m].mean()), "samples": int(m.sum())}
        (points if steady else rejected).append(pt)
    if len(points) < 4:
        raise IdentifyFailed(
            f"identify stribeck: only {len(points)} of {len(d.meta['segments'])} segments at "
            "a steady speed (the plate sticks or cannot follow): friction cannot be fitted")
    breaks = []
    for b in d.meta["breakaways"]:
        rest = run & (t >= b["t_s"] - 0.2) & (t < b["t_s"])
        after = np.flatnonzero(run & (t >= b["t_s"]) & (t < b["t_s"] + b["search_s"]))
        if rest.sum() < 50 or after.size == 0:
            continue
        x0 = float(np.median(x[rest]))
        moved = after[b["dir"] * (x[after] - x0) > BREAK_DETECT_PCT]
        if moved.size == 0:
            raise IdentifyFailed(
                f"identify stribeck: the plate never broke away from rest at {x0:.1f} % "
                f"within {b['search_s']:g} s (stuck, current-limited or too stiff)")
        # the start of the motion: back from the detection to the last sample at rest
        j = int(moved[0])
        while j > after[0] and abs(x[j] - x0) > BREAK_REST_PCT:
            j -= 1
        # the current's trend over the last BREAK_TREND_S at rest, at that instant (the loop
        # puts tens of mA of noise on the current: its peak would overstate Fs)
        w = np.arange(max(int(after[0]), j - int(round(BREAK_TREND_S / TICK))), j + 1)
        if w.size < 10:
            continue
        c = np.polyfit(t[w] - t[j], b["dir"] * f_all[w], 1)
        breaks.append({"dir": b["dir"], "fs_a": float(c[1]), "x_pct": x0,
                       "t_s": float(t[j])})
    if not breaks:
        raise IdentifyFailed("identify stribeck: no breakaway from rest measured")
    vs_pts = np.array([p["v_pct_s"] for p in points])
    f_pts = np.array([p["f_a"] for p in points])
    fs_pts = np.array([b["fs_a"] for b in breaks])
    sgn = np.sign(vs_pts)

    def lsq(vs: float) -> tuple[np.ndarray, float]:
        g = np.exp(-(vs_pts / vs) ** 2)
        a = np.vstack([np.column_stack([sgn, sgn * g, vs_pts]),
                       np.column_stack([np.ones_like(fs_pts), np.ones_like(fs_pts),
                                        np.zeros_like(fs_pts)])])
        y = np.concatenate([f_pts, fs_pts])
        sol, *_ = np.linalg.lstsq(a, y, rcond=None)
        r = y - a @ sol
        return sol, float(r @ r)

    grid = np.geomspace(0.05, 50.0, 241)
    res = np.array([lsq(float(g))[1] for g in grid])
    best = int(np.argmin(res))
    # the data's bound: the largest vs whose fit is as good as the best (within 10 %, and
    # never below what the noise of the points allows)
    floor = max(res[best] * 1.1, res[best] + 1e-6 * len(vs_pts))
    vs_max = float(grid[np.flatnonzero(res <= floor).max()])
    v_min = float(np.min(np.abs(vs_pts)))
    resolvable = vs_max < 0.5 * v_min and best > 0 and res[0] > floor
    vs_cal = float(grid[best]) if resolvable else VS_FROM_BOUND * vs_max
    sol, _ = lsq(vs_cal)
    fc, dfs, visc = (float(s) for s in sol)
    fs = fc + dfs
    if not (fc > 0 and fs >= fc):
        raise IdentifyFailed(f"identify stribeck: no physical fit (Fc {fc:.4g} A, Fs "
                             f"{fs:.4g} A)")
    return {"fc_a": fc, "fs_a": fs, "vs_pct_s": vs_cal, "vs_upper_bound_pct_s": vs_max,
            "vs_resolvable": bool(resolvable), "viscous_a_pct_s": visc,
            "lowest_steady_speed_pct_s": v_min, "points": points, "rejected": rejected,
            "breakaways": breaks, "fs_breakaway_mean_a": float(fs_pts.mean()),
            "fit_residual_rms_a": math.sqrt(float(res[best]) / (len(vs_pts) + len(fs_pts))),
            "spring_used": {"ff_spring_k_a_pct": k, "ff_preload_a": pre,
                            "ff_limp_home_pct": lh}}


def frf_estimate(tr: Mapping[str, np.ndarray], v: Mapping[str, Any], d: Design) -> dict:
    """Cross-spectra over each stroke's window (its linear trend removed), reference as the
    instrument: ``G = sum conj(R) X / sum conj(R) U`` at the multisine's lines."""
    x, i = measured(tr, v)
    r = tr["setpoint_pct"]
    run = _run_mask(tr)
    vel = slope(x, 5)
    f = np.array(d.meta["lines_hz"])
    n_win = int(round(d.meta["window_s"] / TICK))
    bins = np.rint(f * d.meta["window_s"]).astype(int)
    tt = np.arange(n_win, dtype=np.float64)
    s_rx = np.zeros(len(f), complex)
    s_ru = np.zeros(len(f), complex)
    s_uu = np.zeros(len(f))
    s_ux = np.zeros(len(f), complex)
    used, dropped = [], []
    for w0 in d.meta["windows_s"]:
        a = int(round(w0 / TICK))
        sl = slice(a, a + n_win)
        if a + n_win > len(x) or not run[sl].all():
            dropped.append({"t_s": w0, "why": "ECU not in RUN"})
            continue
        vw = vel[sl]
        if np.any(np.diff(np.sign(vw)) != 0) or np.any(np.abs(vw) < 1.0):
            dropped.append({"t_s": w0, "why": "the plate stopped or reversed in the window"})
            continue
        spec = {}
        for name, sig in (("r", r), ("x", x), ("u", i)):
            seg = sig[sl]
            c = np.polyfit(tt, seg, 1)
            spec[name] = np.fft.rfft(seg - np.polyval(c, tt))[bins]
        s_rx += np.conj(spec["r"]) * spec["x"]
        s_ru += np.conj(spec["r"]) * spec["u"]
        s_uu += np.abs(spec["u"]) ** 2
        s_ux += np.conj(spec["u"]) * spec["x"]
        used.append(w0)
    if len(used) < 3:
        raise IdentifyFailed(
            f"identify frf: only {len(used)} of {len(d.meta['windows_s'])} strokes usable "
            f"({dropped[0]['why'] if dropped else 'none'}): no frequency response")
    if not np.all(np.abs(s_ru) > 0) or not np.all(np.abs(s_rx) > 0):
        raise IdentifyFailed("identify frf: no response at the multisine's lines (the plate "
                             "did not move with the excitation)")
    return {"f_hz": f, "g": s_rx / s_ru, "g_h1": s_ux / s_uu, "windows_used": len(used),
            "dropped": dropped}


def frf_weights(f: np.ndarray) -> np.ndarray:
    lo, hi = FRF_BAND_HZ
    return np.where((f >= lo) & (f <= hi), 1.0, FRF_OUT_WEIGHT)


def fit_frf(est: Mapping[str, Any], k_a_pct: float | None = None,
            r_a_pct_s: float | None = None) -> dict:
    """Weighted least squares of ``1/G = J s^2 + R s + K`` (relative error, weight toward
    5..50 Hz); with ``k_a_pct`` and ``r_a_pct_s`` given, only J is fitted. Returns b = 1/J,
    a1 = R/J, a0 = K/J."""
    f, g = np.asarray(est["f_hz"]), np.asarray(est["g"])
    s = 2j * np.pi * f
    z = 1.0 / g
    w = np.sqrt(frf_weights(f)) / np.abs(z)
    if k_a_pct is None or r_a_pct_s is None:
        cols = [s * s, s, np.ones_like(s)]
        y = z
    else:
        cols = [s * s]
        y = z - r_a_pct_s * s - k_a_pct
    a = np.column_stack([c * w for c in cols])
    a_ri = np.vstack([a.real, a.imag])
    y_ri = np.concatenate([(y * w).real, (y * w).imag])
    sol, *_ = np.linalg.lstsq(a_ri, y_ri, rcond=None)
    j = float(sol[0])
    if k_a_pct is None or r_a_pct_s is None:
        r_, k_ = float(sol[1]), float(sol[2])
    else:
        r_, k_ = r_a_pct_s, k_a_pct
    if not j > 0:
        raise IdentifyFailed(f"identify frf: no physical fit (inertia {j:.4g} A/(%/s^2))")
    model = 1.0 / (j * s * s + r_ * s + k_)
    rel = np.abs(model / g - 1.0)
    band = frf_weights(f) == 1.0
    return {"b": 1.0 / j, "a1": r_ / j, "a0": k_ / j,
            "rel_error_rms_band": float(np.sqrt(np.mean(rel[band] ** 2)))}


# ================================================================== the procedure
@dataclass
class Outcome:
    identified: dict[str, dict] = field(default_factory=dict)
    details: dict[str, dict] = field(default_factory=dict)
    cal: dict[str, Any] = field(default_factory=dict)  # the keys the calibration gets
    plots: dict[str, dict] = field(default_factory=dict)


def identify(which: str, icfg: IdentifyConfig, progress: Progress) -> tuple[Outcome, dict]:
    """Run ``which`` (an experiment or ``all``); returns what was identified and the true
    values. The calibration each experiment starts from is the file's (``--cal``) values
    with what the experiments before it identified."""
    from firmware.etb.calibration import PARAMS
    from hil.calfile import to_toml

    truth = true_values(plant_params(icfg))
    names = EXPERIMENTS if which == "all" else (which,)
    out = Outcome()
    designs = {"spring": spring_design, "stribeck": stribeck_design, "frf": frf_design}
    v0 = PARAMS.resolve({**icfg.cal, **icfg.sets})
    validate_runs(icfg, {n: (len(designs[n](v0).t_s)) * TICK for n in names})

    def values() -> dict[str, Any]:
        try:
            return PARAMS.resolve({**icfg.cal, **out.cal, **icfg.sets})
        except ValueError as exc:
            raise IdentifyFailed(f"identify: the identified calibration is refused: {exc}") \
                from None

    def write_cal(path: Path, cal: Mapping[str, Any]) -> None:
        path.write_text(to_toml(PARAMS, "etb", PARAMS.resolve({**cal, **icfg.sets})))

    for name in names:
        v = values()
        d = designs[name](v)
        progress(f"identify {name}: {d.what} ({d.t_s[-1]:.1f} s simulated)")
        icfg_exp = IdentifyConfig(**{**icfg.__dict__, "cal": {**icfg.cal, **out.cal}})
        tr = run_experiment(icfg_exp, name, d.t_s, d.sp_pct, d.overrides, TRACE_COLUMNS,
                            write_cal)
        if name == "spring":
            fit = fit_spring(tr, v, d)
            out.plots["spring"] = {**fit.pop("plot"), "fit": fit}
            out.cal.update(ff_spring_k_a_pct=fit["k_a_pct"], ff_preload_a=fit["preload_a"],
                           ff_limp_home_pct=fit["limp_home_pct"])
            ident = out.identified
            ident["ff_spring_k_a_pct"] = entry(fit["k_a_pct"], truth["ff_spring_k_a_pct"],
                                               "A/%", "spring: slope of the current on the "
                                               "moving samples")
            ident["ff_preload_a"] = entry(fit["preload_a"], truth["ff_preload_a"], "A",
                                          "spring: the current's step across limp-home / 2")
            ident["ff_limp_home_pct"] = entry(fit["limp_home_pct"], truth["ff_limp_home_pct"],
                                              "%", "spring: line search for the best fit")
            ident["hysteresis_half_width_a"] = entry(
                fit["half_width_a"], truth["friction_fc_a"], "A",
                "spring: half the gap between the opening and the closing branch at zero speed "
                "(the ramps at two speeds separate the viscous share), against the plant's "
                "Fc; not written to the calibration (stribeck measures Fc and Fs)")
            if fit["viscous_a_pct_s"] is not None:
                ident["viscous_a_pct_s"] = entry(
                    fit["viscous_a_pct_s"], truth["viscous_a_pct_s"], "A/(%/s)",
                    "spring: the branches' gap grows with the ramp's speed by 2 R v (R = "
                    "a1/b); used by frf for a1")
            out.details["spring"] = {k: fit[k] for k in fit}
            progress(f"identify spring: k {fit['k_a_pct']:.5f} A/%, preload "
                     f"{fit['preload_a']:.3f} A, limp-home {fit['limp_home_pct']:.2f} %, "
                     f"hysteresis +/- {fit['half_width_a']:.3f} A"
                     + (f", viscous {fit['viscous_a_pct_s']:.2e} A/(%/s)"
                        if fit["viscous_a_pct_s"] is not None else ""))
        elif name == "stribeck":
            fit = fit_stribeck(tr, v, d)
            out.plots["stribeck"] = fit
            out.cal.update(friction_fc_a=fit["fc_a"], friction_fs_a=fit["fs_a"],
                           friction_vs_pct_s=max(fit["vs_pct_s"], 0.01),
                           friction_mode="stribeck")
            out.details["stribeck"] = fit
            ident = out.identified
            ident["friction_fc_a"] = entry(fit["fc_a"], truth["friction_fc_a"], "A",
                                           "stribeck: sliding segments, least squares")
            ident["friction_fs_a"] = entry(fit["fs_a"], truth["friction_fs_a"], "A",
                                           "stribeck: breakaway current at rest (v = 0 "
                                           "points of the same least squares)")
            how = ("stribeck: least squares" if fit["vs_resolvable"] else
                   f"stribeck: NOT resolvable (steady sliding only from "
                   f"{fit['lowest_steady_speed_pct_s']:.1f} %/s, a breakaway crosses 3 vs in "
                   f"less than a sample); the data bound it to <= "
                   f"{fit['vs_upper_bound_pct_s']:.2f} %/s, the calibration gets a third of "
                   "that")
            ident["friction_vs_pct_s"] = entry(fit["vs_pct_s"], truth["friction_vs_pct_s"],
                                               "%/s", how, resolvable=fit["vs_resolvable"],
                                               upper_bound=fit["vs_upper_bound_pct_s"])
            if "viscous_a_pct_s" not in ident:  # the spring's two speeds measure it better
                ident["viscous_a_pct_s"] = entry(
                    fit["viscous_a_pct_s"], truth["viscous_a_pct_s"], "A/(%/s)",
                    "stribeck: slope of friction against speed (R = a1/b); used by frf for a1")
            progress(f"identify stribeck: Fc {fit['fc_a']:.3f} A, Fs {fit['fs_a']:.3f} A, "
                     f"vs <= {fit['vs_upper_bound_pct_s']:.2f} %/s (not resolvable: "
                     f"{not fit['vs_resolvable']}), viscous {fit['viscous_a_pct_s']:.2e} "
                     "A/(%/s)")
        else:
            est = frf_estimate(tr, v, d)
            k_a = float(v["ff_spring_k_a_pct"])
            if out.details.get("spring", {}).get("viscous_a_pct_s") is not None:
                r_a, r_src = out.details["spring"]["viscous_a_pct_s"], "the spring ramps"
            elif "stribeck" in out.details:
                r_a, r_src = out.details["stribeck"]["viscous_a_pct_s"], "stribeck's slope"
            else:
                r_a, r_src = float(v["gth_a1"]) / float(v["gth_b"]), "the calibration"
            fit = fit_frf(est, k_a, r_a)
            free = fit_frf(est)
            out.plots["frf"] = {"est": est, "fit": fit, "free": free}
            out.cal.update(gth_b=fit["b"], gth_a1=fit["a1"], gth_a0=fit["a0"])
            k_src = "spring" if "spring" in out.details else "the calibration"
            ident = out.identified
            ident["gth_b"] = entry(fit["b"], truth["gth_b"], "%/s^2/A",
                                   "frf: weighted fit of 1/G = (s^2 + a1 s + a0)/b over the "
                                   f"lines, 5..50 Hz weighted; free fit {free['b']:.1f}")
            ident["gth_a1"] = entry(fit["a1"], truth["gth_a1"], "1/s",
                                    f"a1 = b R, R from {r_src} (the FRF's 5..50 Hz band does "
                                    f"not resolve it: free fit {free['a1']:.3g})")
            ident["gth_a0"] = entry(fit["a0"], truth["gth_a0"], "1/s^2",
                                    f"a0 = b K, K = ff_spring_k_a_pct from {k_src} (free fit "
                                    f"{free['a0']:.3g})")
            out.details["frf"] = {"lines_hz": est["f_hz"], "g_re": est["g"].real,
                                  "g_im": est["g"].imag, "windows_used": est["windows_used"],
                                  "dropped": est["dropped"], "fit": fit, "free_fit": free,
                                  "design": d.meta}
            progress(f"identify frf: b {fit['b']:.0f} %/s^2/A, a1 {fit['a1']:.3f} 1/s, a0 "
                     f"{fit['a0']:.2f} 1/s^2 ({est['windows_used']} strokes, fit error "
                     f"{100 * fit['rel_error_rms_band']:.1f} % rms in 5..50 Hz)")
    return out, truth


# ================================================================== plot
def plot(out: Outcome, truth: Mapping[str, float], path: Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [n for n in ("spring", "stribeck", "frf") if n in out.plots]
    n_ax = len(panels) + (1 if "frf" in panels else 0)
    fig = Figure(figsize=(7.0 * min(n_ax, 2), 5.0 * ((n_ax + 1) // 2)), dpi=100)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot((n_ax + 1) // 2, min(n_ax, 2), j + 1) for j in range(n_ax)]
    ax_iter = iter(axes)
    t = truth
    if "spring" in out.plots:
        ax = next(ax_iter)
        p = out.plots["spring"]
        fit = p["fit"]
        ax.plot(p["x"], p["i"], ".", ms=1.0, color="0.6", label="measured (TPS, current sense)")
        xs = np.linspace(0.0, 100.0, 2001)
        for sgn, ls in ((1.0, "-"), (-1.0, "--")):
            ax.plot(xs, spring_current(xs, fit["k_a_pct"], fit["preload_a"],
                                       fit["limp_home_pct"]) + sgn * fit["half_width_a"],
                    "C0" + ls, lw=1.2, label="fit, opening" if sgn > 0 else "fit, closing")
        for sgn in (1.0, -1.0):
            ax.plot(xs, spring_current(xs, t["ff_spring_k_a_pct"], t["ff_preload_a"],
                                       t["ff_limp_home_pct"]) + sgn * t["friction_fc_a"],
                    "C3:", lw=1.2, label="true spring + preload +/- Fc" if sgn > 0 else None)
        ax.set_xlabel("position [%]")
        ax.set_ylabel("current [A]")
        ax.set_title("spring: quasi-static ramp (seed Fig. 3)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    if "stribeck" in out.plots:
        ax = next(ax_iter)
        p = out.plots["stribeck"]
        pv = np.array([q["v_pct_s"] for q in p["points"]])
        pf = np.array([q["f_a"] for q in p["points"]])
        ax.plot(pv, pf, "o", color="C0", label="steady sliding segments")
        if p["rejected"]:
            ax.plot([q["v_pct_s"] for q in p["rejected"]], [q["f_a"] for q in p["rejected"]],
                    "x", color="0.5", label="not steady (left out)")
        ax.plot([0.0] * len(p["breakaways"]), [b["dir"] * b["fs_a"] for b in p["breakaways"]],
                "s", color="C1", label="breakaway at rest")
        vv = np.concatenate([-np.geomspace(300, 0.01, 400), np.geomspace(0.01, 300, 400)])

        def curve(fc: float, fs: float, vs: float, r: float) -> np.ndarray:
            return np.sign(vv) * (fc + (fs - fc) * np.exp(-(vv / vs) ** 2)) + r * vv

        ax.plot(vv, curve(p["fc_a"], p["fs_a"], p["vs_pct_s"], p["viscous_a_pct_s"]), "C0-",
                lw=1.2, label="fit")
        ax.plot(vv, curve(t["friction_fc_a"], t["friction_fs_a"], t["friction_vs_pct_s"],
                          t["viscous_a_pct_s"]), "C3:", lw=1.2, label="true")
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("speed [%/s]")
        ax.set_ylabel("friction current I - spring [A]")
        ax.set_title("stribeck: friction against speed (seed Fig. 4)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    if "frf" in out.plots:
        ax_m, ax_p = next(ax_iter), next(ax_iter)
        p = out.plots["frf"]
        f, g = np.asarray(p["est"]["f_hz"]), np.asarray(p["est"]["g"])
        ff = np.geomspace(1.0, 100.0, 300)
        s = 2j * np.pi * ff

        def model(b: float, a1: float, a0: float) -> np.ndarray:
            return b / (s * s + a1 * s + a0)

        curves = ((model(p["fit"]["b"], p["fit"]["a1"], p["fit"]["a0"]), "C0-", "fit"),
                  (model(p["free"]["b"], p["free"]["a1"], p["free"]["a0"]), "C2--",
                   "free 3-parameter fit"),
                  (model(t["gth_b"], t["gth_a1"], t["gth_a0"]), "C3:", "true"))
        def phase(h: np.ndarray) -> np.ndarray:  # G_th lags by 0 .. 180 deg: no wrap at 180
            deg = np.degrees(np.angle(h))
            return np.where(deg > 90.0, deg - 360.0, deg)

        ax_m.loglog(f, np.abs(g), "o", color="k", label="measured S_r,theta / S_r,u")
        ax_p.semilogx(f, phase(g), "o", color="k", label="measured")
        for c, style, label in curves:
            ax_m.loglog(ff, np.abs(c), style, lw=1.2, label=label)
            ax_p.semilogx(ff, phase(c), style, lw=1.2, label=label)
        for ax in (ax_m, ax_p):
            ax.axvspan(*FRF_BAND_HZ, color="C0", alpha=0.06)
            ax.grid(alpha=0.3, which="both")
            ax.set_xlabel("frequency [Hz]")
        ax_m.set_ylabel("|G_th| [%/A]")
        ax_p.set_ylabel("phase [deg]")
        ax_m.set_title("frf: G_th = b / (s^2 + a1 s + a0), 5..50 Hz weighted")
        ax_m.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)


# ================================================================== results
def run_identify(which: str, icfg: IdentifyConfig, progress: Progress) -> dict:
    """``hil identify WHICH``: the experiments, then ``identified.json``, ``calibration.toml``
    and ``identify.png`` in ``icfg.out``; returns the JSON."""
    from firmware.etb.calibration import PARAMS
    from hil.calfile import to_toml
    from hil.run.experiment import write_json

    outdir = Path(icfg.out)
    out, truth = identify(which, icfg, progress)
    try:
        values = PARAMS.resolve({**icfg.cal, **out.cal})
    except ValueError as exc:
        raise IdentifyFailed(f"identify: the identified calibration is refused: {exc}") from None
    (outdir / "calibration.toml").write_text(
        f"# Identified by `hil identify {which}` (identified.json has each value beside the "
        "plant's).\n" + to_toml(PARAMS, "etb", values))
    result = {
        "experiment": which,
        "target": icfg.target,
        "seed": icfg.seed,
        "transport": icfg.transport,
        "cal_file": icfg.cal_file,
        "plant_file": icfg.run_fields.get("plant_file"),
        "identified": out.identified,
        "calibration": "calibration.toml",
        "calibration_keys": {k: _toml_typed(k, values[k]) for k in out.cal},
        "experiments": out.details,
        "runs": {n: f"runs/{n}" for n in out.details},
    }
    write_json(outdir / "identified.json", result)
    plot(out, truth, outdir / "identify.png", f"hil identify {which} (seed {icfg.seed})")
    return result


def _toml_typed(key: str, value: Any) -> Any:
    """A resolved value as the calibration file writes it (an enum's label, a flag's bool)."""
    from firmware.etb.calibration import PARAMS

    p = PARAMS[key]
    if p.kind == "enum":
        return p.choices[int(value)]
    if p.kind == "bool":
        return bool(value)
    return value
