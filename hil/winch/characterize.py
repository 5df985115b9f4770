"""``hil characterize winch``: the paper's valve and efficiency experiments on the emulated winch.

Section II of the seed paper measures the valve before it is controlled: its hysteresis with
and without dither, its dead band, its speed/voltage curve after the dead band is removed
(Fig. 2), and (simulator, Fig. 8) the efficiency over line speed and load. The valve
experiments run through the real HIL (``hil.run.experiment.run_experiment``: the ECU and plant
processes, lockstep, the run's transport), the ECU in its actuator test routine
(``control_mode=ramp_test``: a quasi-static triangle of linear-model voltage through the same
corrections and dither as the PID's output); the efficiency sweep solves the plant's steady
states (the paper's was a simulator study too). Each experiment's run can be re-run by hand
from ``OUT/runs/NAME/``.

* ``hysteresis``: the same triangle (+-2.5 V corrected, 40 s) with dither off and on; the
  hysteresis width at mid speed (``hil.winch.metrics.hysteresis_width_v`` on the ECU's
  corrected voltage, before the dither) and the top speed of each. The paper: dither reduces
  the hysteresis and lets the spool travel further, about +10 % of top speed.
* ``deadband``: dead-band and gain correction off (``linearize_enable=0``), dither on, a
  +-4.2 V triangle around the band's centre (1.5 .. 9.9 V): on each branch the speed just
  outside the band is fitted by a line and extrapolated to zero; the rising and falling
  branches' edges are averaged (the hysteresis and the speed lag shift them by equal
  amounts, opposite ways).
* ``gain``: dead-band correction on, gain correction off, dither on, the +-2.5 V triangle:
  the speed/voltage curve (both branches averaged), fitted by the calibration's model (linear
  to a knee, steeper beyond, symmetric); then the same triangle with the correction on, whose
  speed is compared with the linear model ``K u`` from 0.5 V to 90 % of the amplitude (the
  check that the corrected valve acts as a linear servo valve; the tips of a triangle show the
  play's turnaround, not the curve).
* ``efficiency``: steady states at line speeds +-0.25 .. 3 m/s and the paper's four loads
  (``plant_emulator.winch.model.efficiency_sweep``), beside the paper's figures.
* ``all``: the four; the measured dead band and gain go into ``OUT/calibration.toml``
  (``hil run winch --cal OUT/calibration.toml``).

Outputs: ``characterize.json``, ``calibration.toml`` (deadband/gain/all), one PNG per
experiment, ``runs/``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hil.run.experiment import IdentifyConfig, IdentifyFailed, run_experiment, write_json
from hil.winch.metrics import hysteresis_width_v

CHOICES = ("hysteresis", "deadband", "gain", "efficiency", "all")
RAMP_PERIOD_S = 40.0  # quarter period 10 s: 240 speed time constants (1/24 s)
RAMP_AMP_V = 2.5  # corrected voltage: past the knee (1.68 V) to near the pump's flow limit
DEADBAND_RAMP_AMP_V = 4.2  # around the band's centre 5.745 V: 1.55 .. 9.95 V of 0..10 V
EDGE_FIT_RPS = (0.15, 1.5)  # the speeds fitted just outside the band, each side
GAIN_FIT_MAX_FRACTION = 0.95  # of the top speed: the pump's flow limit is not the valve's gain
LINEAR_CHECK_MIN_V = 0.5  # the linearity check's relative error from |u| >= this ...
# ... up to this fraction of the triangle's amplitude: at its tips the falling branch has not
# yet crossed the play (the residual hysteresis, 5.55 rps/V steep beyond the knee), so the two
# branches' mean there is the rising branch's, not the valve's curve
LINEAR_CHECK_MAX_FRACTION = 0.9
PAPER = {
    "dither_top_speed_gain": 0.10,  # "a 1[0] % increase in the maximum angular velocity"
    "deadband_lo_v": 4.37, "deadband_hi_v": 7.12,
    "gain_lin_rps_per_v": 1.8, "gain_knee_v": 1.68, "speed_at_minus_2v_rps": -4.8,
    "efficiency": {"reel_out_peak_pct": {"8896": 90, "1112": 80},
                   "reel_in_low_speed_pct": {"8896": 26, "1112": 44},
                   "reel_in_top_speed_pct": {"1112": 68}, "mean_pct": 60},
}
COLUMNS = ("t_ms", "ecu_state", "corr_v", "pid_v", "speed_rps")
Progress = Callable[[str], None]


def _ramp(icfg: IdentifyConfig, name: str, overrides: Mapping[str, Any],
          period_s: float) -> dict[str, np.ndarray]:
    """One triangle of ``period_s`` through the HIL: the heave reference is flat (the test
    routine ignores it); returns the trace (the first tick of RUN on)."""
    t = np.array([0.0, period_s])
    ov = {"control_mode": "ramp_test", "ramp_period_s": period_s, **overrides}
    tr = run_experiment(icfg, name, t, np.zeros(2), ov, COLUMNS)
    run = tr["ecu_state"] == 1
    return {k: v[run] for k, v in tr.items()}


def _branch_mean(u: np.ndarray, w: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """The speed at each ``grid`` voltage, the mean of the rising and the falling branch of a
    triangle (NaN where one branch does not reach it)."""
    du = np.diff(u, prepend=u[0])
    out = []
    for rising in (du > 0, du < 0):
        uu, ww = u[rising], w[rising]
        order = np.argsort(uu, kind="stable")
        out.append(np.interp(grid, uu[order], ww[order], left=np.nan, right=np.nan))
    return (out[0] + out[1]) / 2


# ---------------------------------------------------------------------------- experiments
def hysteresis(icfg: IdentifyConfig, period_s: float = RAMP_PERIOD_S) -> dict:
    off = _ramp(icfg, "hysteresis_dither_off", {"dither_enable": 0, "gain_correction_enable": 0,
                                                "ramp_amp_v": RAMP_AMP_V}, period_s)
    on = _ramp(icfg, "hysteresis_dither_on", {"dither_enable": 1, "gain_correction_enable": 0,
                                              "ramp_amp_v": RAMP_AMP_V}, period_s)
    res = {}
    for name, tr in (("dither_off", off), ("dither_on", on)):
        width = hysteresis_width_v(tr["corr_v"], tr["speed_rps"])
        if width is None:
            raise IdentifyFailed(f"characterize hysteresis: no ramp in the {name} run's trace")
        res[name] = {"hysteresis_width_v": width,
                     "top_speed_rps": float(np.max(np.abs(tr["speed_rps"])))}
    a, b = res["dither_off"], res["dither_on"]
    res["width_reduction_pct"] = 100.0 * (1.0 - b["hysteresis_width_v"] / a["hysteresis_width_v"])
    res["top_speed_gain_pct"] = 100.0 * (b["top_speed_rps"] / a["top_speed_rps"] - 1.0)
    res["_curves"] = {"dither_off": off, "dither_on": on}
    return res


def _edge_v(v: np.ndarray, w: np.ndarray, side: int) -> float:
    """The voltage where the speed on one side of the band extrapolates to zero: a line
    fitted to the speeds ``EDGE_FIT_RPS`` outside it, on the rising and falling branches
    separately, averaged."""
    lo, hi = EDGE_FIT_RPS
    dv = np.diff(v, prepend=v[0])
    edges = []
    for branch in (dv > 0, dv < 0):
        sel = branch & (side * w >= lo) & (side * w <= hi)
        if sel.sum() < 50:
            raise IdentifyFailed("characterize deadband: too few samples beside the band")
        slope, icpt = np.polyfit(v[sel], w[sel], 1)
        edges.append(-icpt / slope)
    return float(np.mean(edges))


def deadband(icfg: IdentifyConfig, base: Mapping[str, Any],
             period_s: float = RAMP_PERIOD_S) -> dict:
    tr = _ramp(icfg, "deadband", {"linearize_enable": 0, "ramp_amp_v": DEADBAND_RAMP_AMP_V},
               period_s)
    mid = (float(base["deadband_lo_v"]) + float(base["deadband_hi_v"])) / 2
    v = mid + tr["corr_v"]  # correction off: the valve voltage before the dither
    lo, hi = _edge_v(v, tr["speed_rps"], -1), _edge_v(v, tr["speed_rps"], +1)
    return {"deadband_lo_v": lo, "deadband_hi_v": hi, "_curve": {"v": v, "w": tr["speed_rps"]}}


def fit_gain(u: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """The calibration's curve ``|w| = g1 |u|`` to the knee, ``g1 knee + g2 (|u| - knee)``
    beyond, least squares over a grid of knees (below the pump's flow limit)."""
    a, s = np.abs(u), np.abs(w)
    ok = np.isfinite(s) & (s < GAIN_FIT_MAX_FRACTION * np.nanmax(s)) & (a > 0.1)
    a, s = a[ok], s[ok]
    best = None
    for knee in np.arange(0.8, min(2.4, a.max() - 0.1), 0.01):
        x = np.stack([np.minimum(a, knee), np.maximum(a - knee, 0.0)], axis=1)
        (g1, g2), *_ = np.linalg.lstsq(x, s, rcond=None)
        sse = float(np.sum((x @ np.array([g1, g2]) - s) ** 2))
        if best is None or sse < best[0]:
            best = (sse, float(knee), float(g1), float(g2))
    if best is None:
        raise IdentifyFailed("characterize gain: the ramp did not pass the knee")
    _, knee, g1, g2 = best
    return {"gain_lin_rps_per_v": g1, "gain_knee_v": knee, "gain_hi_rps_per_v": g2}


def gain(icfg: IdentifyConfig, cal: Mapping[str, Any], k_lin: float,
         period_s: float = RAMP_PERIOD_S) -> dict:
    grid = np.linspace(-RAMP_AMP_V, RAMP_AMP_V, 201)
    raw = _ramp(icfg, "gain_uncorrected", {**cal, "gain_correction_enable": 0,
                                           "ramp_amp_v": RAMP_AMP_V}, period_s)
    w_raw = _branch_mean(raw["corr_v"], raw["speed_rps"], grid)
    fit = fit_gain(grid, w_raw)
    lin = _ramp(icfg, "gain_corrected", {**cal, **fit, "gain_correction_enable": 1,
                                         "ramp_amp_v": RAMP_AMP_V}, period_s)
    w_lin = _branch_mean(lin["pid_v"], lin["speed_rps"], grid)
    want = fit["gain_lin_rps_per_v"] * grid
    big = ((np.abs(grid) >= LINEAR_CHECK_MIN_V) & np.isfinite(w_lin)
           & (np.abs(grid) <= LINEAR_CHECK_MAX_FRACTION * RAMP_AMP_V))
    top = float(np.nanmax(np.abs(want)))
    return {**fit,
            "speed_at_minus_2v_rps": float(np.interp(-2.0, grid, w_raw)),
            "linear_max_error_pct": float(np.max(np.abs(w_lin[big] - want[big])
                                                 / np.abs(want[big]))) * 100.0,
            "linear_max_error_pct_of_full_scale":
                float(np.nanmax(np.abs(w_lin - want))) / top * 100.0,
            "linear_check_from_v": LINEAR_CHECK_MIN_V,
            "linear_check_to_v": LINEAR_CHECK_MAX_FRACTION * RAMP_AMP_V, "k_lin_paper": k_lin,
            "_curves": {"grid": grid, "uncorrected": w_raw, "corrected": w_lin}}


def efficiency(plant: Mapping[str, Any] | None) -> dict:
    from plant_emulator.winch.model import SWEEP_SPEEDS_M_S, efficiency_sweep
    from plant_emulator.winch.params import PAPER_LOADS_N, winch_params

    eta = efficiency_sweep(winch_params(plant)) * 100.0
    speeds = np.array(SWEEP_SPEEDS_M_S)
    out_side, in_side = speeds < 0, speeds > 0
    slow = np.argmin(np.where(in_side, speeds, np.inf))
    fast = np.argmax(speeds)
    rows = {}
    for f, row in zip(PAPER_LOADS_N, eta, strict=True):
        rows[f"{f:.0f}"] = {"reel_out_peak_pct": float(np.max(row[out_side])),
                            "reel_in_low_speed_pct": float(row[slow]),
                            "reel_in_top_speed_pct": float(row[fast])}
    gen = efficiency_sweep(winch_params(plant), key="generator_efficiency") * 100.0
    as_generator = {"reel_out_peak_pct": {f"{f:.0f}": float(np.max(row[out_side]))
                                          for f, row in zip(PAPER_LOADS_N, gen, strict=True)},
                    "mean_pct": float(np.mean(gen))}
    return {"loads_n": list(PAPER_LOADS_N), "line_speeds_m_s": speeds.tolist(),
            "efficiency_pct": eta.tolist(), "by_load": rows, "mean_pct": float(np.mean(eta)),
            "as_generator": as_generator}


# ---------------------------------------------------------------------------- the command
def run_characterize(which: str, icfg: IdentifyConfig, progress: Progress,
                     ramp_period_s: float = RAMP_PERIOD_S) -> dict:
    """Run ``which`` (one of ``CHOICES``), the valve's triangles ``ramp_period_s`` long;
    writes the outputs of the module docstring."""
    from firmware.winch.calibration import PARAMS

    out = Path(icfg.out)
    base = PARAMS.resolve({**icfg.cal, **icfg.sets})
    res: dict[str, Any] = {}
    measured: dict[str, float] = {}
    todo = CHOICES[:-1] if which == "all" else (which,)
    for name in todo:
        progress(f"characterize {name} ...")
        if name == "hysteresis":
            res[name] = hysteresis(icfg, ramp_period_s)
        elif name == "deadband":
            res[name] = deadband(icfg, base, ramp_period_s)
            measured.update({k: res[name][k] for k in ("deadband_lo_v", "deadband_hi_v")})
        elif name == "gain":
            res[name] = gain(icfg, measured, float(base["gain_lin_rps_per_v"]), ramp_period_s)
            measured.update({k: res[name][k] for k in
                             ("gain_lin_rps_per_v", "gain_knee_v", "gain_hi_rps_per_v")})
        else:
            res[name] = efficiency(icfg.run_fields.get("plant"))
    from hil.winch.characterize_plot import plot_results

    for name, r in res.items():
        plot_results(name, r, out / f"{name}.png")
    clean = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")}
             for k, v in res.items()}
    report = {"results": clean, "paper": PAPER, "measured_calibration": measured}
    write_json(out / "characterize.json", report)
    if measured:
        _write_cal(out / "calibration.toml", {**icfg.cal, **measured})
    return report


def _write_cal(path: Path, values: Mapping[str, Any]) -> None:
    from firmware.winch.calibration import PARAMS
    from hil.calfile import to_toml

    path.write_text("# The winch calibration with the dead band and gain curve measured by "
                    "`hil characterize winch` on the emulated valve.\n"
                    + to_toml(PARAMS, "winch", PARAMS.resolve(values)))
