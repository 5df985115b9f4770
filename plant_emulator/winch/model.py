"""Proportional-valve hydraulic winch plant: valve (solenoid, play, spool, dead band, nonlinear
gain), radial piston motor with leakage and friction, drum, line load, load-sensing pump.

Sign convention (SPEC): positive motor speed and angle = REEL IN; the line tension ``F >= 0``
pulls the line out. Units: V (valve, V-equivalent spool), rps and rev (motor), bar, L/min, N, W.

State (floats): solenoid output ``x_f`` (V), play output ``y`` (V), spool ``s`` (V-equivalent),
motor speed ``omega`` (rps), angle (rev). Per 1 ms tick the control voltage ``v`` (clamped to
``0..Us``) is held and ``substeps`` substeps of h = 0.1 ms are taken:

Valve::

    x_f += (v - x_f) (1 - e^(-h/tau_sol))          pilot solenoid lag (exact for v held)
    y    = min(max(y, x_f - r), x_f + r)           play operator: hysteresis of width 2 r
    s   += (y - s) (1 - e^(-h/tau_spool))          spool lag (held while a spool-stuck fault acts)

Flow map (no-load motor speed the valve's flow stands for, rps; the load-sensing compensator
keeps it independent of the load)::

    inside [lo, hi]:  q = 0                        dead band: the spool blocks all flow
    u = s - hi (s > hi) or s - lo (s < lo)         signed corrected voltage
    q = sign(u) g1 |u|                             |u| <= knee (1.8 rps/V)
    q = sign(u) (g1 knee + g2 (|u| - knee))        beyond it (5.55 rps/V: -2 V -> -4.8 rps)
    |q| <= (Q_pump_max - Q_pilot) / D              pump flow limit

Motor (``dp`` = pressure of the reel-in port minus the reel-out port; the torque balance of the
drum is quasi-static, the speed dynamics lumped into one lag)::

    dp = F (D_drum/2) 2 pi / D + T_f sat(omega / 0.01 rps) 2 pi / D      bar
    near the relief the meter-in loses its pressure drop:
        q *= sqrt((p_relief - p_back - dp_in) / margin), clipped to 0..1
    omega_ss = q - C dp / D                        leakage C dp goes past the motor
    omega   += (omega_ss - omega) (1 - e^(-h/tau_m)),   tau_m = tau_speed - tau_sol - tau_spool
    angle   += h (omega_old + omega) / 2

``tau_speed`` is the paper's 1/24 s for the whole chain: the three lags have the same sum of time
constants, so the chain's step response still reaches 63 % after about 1/24 s.

Pump and powers (``hydraulics``; once per tick for the trace, not in the substeps)::

    Q_port  = D q                                  the valve's metered flow into the motor's
                                                   ports (signed; D omega + C dp once settled)
    p_inlet = p_back + max(dp sign(Q_port), 0)     the pump feeds the port the spool opens
    p_pump  = min(max(p_inlet + margin, p_standby), p_relief)
    Q_pump  = |Q_port| + Q_pilot
    P_in    = p_pump Q_pump                        hydraulic power leaving the pump (paper)
    P_out   = F v_line                             >0 reeling in against the load
    P_shaft = P_in / (eta_vol eta_mech)            the pump's drive (not in the efficiency)

While the load overruns the motor (reeling out, ``dp > 0``, ``Q_port < 0``) the inlet is the low
side: the pump sits at standby and the load's power is throttled in the valve's meter-out. A heavy
load leaks out through the motor at ``C dp / D`` with the valve at neutral (no brake modelled).

Efficiency (:func:`efficiency`, one definition for both quadrants): ``eta = |P_out| / (|P_out| +
L)`` with ``L = P_in - max(P_out, 0)`` the pump power that did not become line work. Reeling in
against the load it is ``P_out / P_in``, the paper's (input from the pump's flow and pressure,
output from line tension and velocity). Reeling out with the load assisting it is ``|P_out| /
(|P_out| + P_in)`` [ASSUMED: the paper reports ~90 % there without its definition; ``P_out /
P_in`` would exceed 100 % (the load, not the pump, supplies the power) and ``P_in / |P_out|``
would reward a pump that works hardest; this ratio is the share of all power handled that the
load supplied, 1 for a free-wheeling lowering and falling as the pump's standby costs more].
:func:`generator_efficiency` is the other reading (the drive as a generator), reported beside.

Tuned figures (defaults, checked by tests/winch/test_winch_plant.py; the paper's in brackets):
a +-2.5 V corrected triangular ramp over 40 s (``triangle_ramp``) shows a hysteresis width at mid
speed of 0.35 V without dither (2 r = 0.33 V plus 0.02 V of lag) and 0.10 V with a 0.3 V peak
100 Hz dither held per 1 ms tick (-71 %: about 0.12 V of it reaches the play), and a top speed
10.5 % higher with dither [about +10 %]. Efficiency (``efficiency_sweep``, +-0.25..3 m/s): reel
in, 8896 N 26 % at 0.25 m/s [26 %] climbing to 78 % at 3 m/s [digits lost], 1112 N 44 % [44 %]
climbing to 69 % [68 %]; reel out, peak 81 % at 1112 N [80 %] and 99 % at 8896 N [90 %]; mean
over the grid 77 % [about 60 %]. The two misses: the heavy load's overrunning costs the pump
only its standby pressure times less than the motor's flow (the leakage feeds the inlet), so no
load-independent loss brings it down to 90 % without also ruining the light load's 80 %; and the
paper's own reel-in end points pin the reel-in mean near 66 % (its curves climb like
v / (v + v0)), so its overall 60 % would need reel-out curves far below their peaks over most of
the range, which none of the losses it names gives here.

Measurement noise: only the load pin's reading is noisy (seeded Gaussian, ``sample_tension_n``);
the physics uses the true tension, so two seeds give bit-identical states.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from canlayer.timebase import TICK_S
from plant_emulator.winch.params import DEFAULT_WINCH, PAPER_LOADS_N, WinchParams

_NOISE_BLOCK = 4096
FRICTION_EPS_RPS = 0.01  # friction's sign is regularised over +-0.01 rps (no chatter at rest)
W_PER_BAR_LPM = 1e5 / 60000.0  # 1 bar x 1 L/min = 1.667 W
_S_PER_MIN = 60.0


class SubstepConstants(NamedTuple):
    """What one substep of ``WinchPlant.step_tick`` needs, computed once from the params."""

    a_sol: float  # 1 - e^(-h/tau_sol)
    r: float  # play half width, V
    a_spool: float  # 1 - e^(-h/tau_spool)
    lo: float  # dead band, V
    hi: float
    g1: float  # rps/V up to the knee
    knee: float  # V
    q_knee: float  # g1 * knee, rps
    g2: float  # rps/V beyond the knee
    q_cap: float  # pump flow limit, rps-equivalent
    bar_per_n: float  # motor pressure per newton of tension
    friction_bar: float  # motor pressure of the friction torque
    inv_eps: float  # 1 / FRICTION_EPS_RPS
    leak_rps_per_bar: float  # C / D: speed the leakage costs per bar
    dp_relief: float  # inlet pressure above which the meter-in loses its drop, bar
    inv_margin: float  # 1 / margin (0: a step at relief - back)
    a_motor: float  # 1 - e^(-h/tau_m)
    half_h: float  # h/2, s
    supply: float  # V


class Hydraulics(NamedTuple):
    """The pump and motor quantities at one instant (``hydraulics``)."""

    flow_lpm: float  # Q_port: flow into the motor's ports, signed (+ reels in)
    p_pump_bar: float
    dp_bar: float  # reel-in port minus reel-out port
    power_in_w: float  # p_pump Q_pump, hydraulic power leaving the pump
    power_out_w: float  # F v_line, >0 reeling in against the load
    pump_flow_lpm: float
    shaft_power_w: float  # the pump's drive power


# ---------------------------------------------------------------------------- static relations
def corrected_to_valve_v(u_v: float, p: WinchParams = DEFAULT_WINCH) -> float:
    """The paper's dead-band correction: valve voltage for a corrected voltage ``u`` (u > 0:
    hi + u, u < 0: lo + u, 0: the neutral centre), clamped to 0..Us."""
    v = p.deadband_hi_v + u_v if u_v > 0.0 else p.deadband_lo_v + u_v if u_v < 0.0 \
        else p.neutral_v
    return min(max(v, 0.0), p.supply_v)


def flow_speed_rps(spool_v: float, p: WinchParams = DEFAULT_WINCH) -> float:
    """The flow map: no-load speed the valve's flow stands for at spool ``spool_v``, rps
    (dead band, the two gains, the pump flow limit; see the module docstring)."""
    if p.deadband_lo_v <= spool_v <= p.deadband_hi_v:
        return 0.0
    u = spool_v - p.deadband_hi_v if spool_v > p.deadband_hi_v else p.deadband_lo_v - spool_v
    q = (p.gain_rps_per_v * u if u <= p.knee_v
         else p.gain_rps_per_v * p.knee_v + p.gain_beyond_knee_rps_per_v * (u - p.knee_v))
    q = min(q, _q_cap(p))
    return q if spool_v > p.deadband_hi_v else -q


def spool_for_flow_v(q_rps: float, p: WinchParams = DEFAULT_WINCH) -> float:
    """Inverse of :func:`flow_speed_rps` outside the dead band (0 -> the neutral centre)."""
    if q_rps == 0.0:
        return p.neutral_v
    if abs(q_rps) > _q_cap(p):
        raise ValueError(f"{q_rps} rps is beyond the pump's flow limit")
    a, g1 = abs(q_rps), p.gain_rps_per_v
    q_knee = g1 * p.knee_v
    u = a / g1 if a <= q_knee else p.knee_v + (a - q_knee) / p.gain_beyond_knee_rps_per_v
    return p.deadband_hi_v + u if q_rps > 0.0 else p.deadband_lo_v - u


def _q_cap(p: WinchParams) -> float:
    """Pump flow limit as a speed, rps: (Q_max - Q_pilot) / D."""
    return (p.pump_max_flow_lpm - p.pilot_flow_lpm) / (p.motor_displacement_l * _S_PER_MIN)


def motor_dp_bar(p: WinchParams, tension_n: float, speed_rps: float) -> float:
    """dp = load pressure + friction pressure sat(omega / 0.01 rps), bar."""
    x = speed_rps / FRICTION_EPS_RPS
    sat = 1.0 if x >= 1.0 else -1.0 if x <= -1.0 else x
    return tension_n * p.bar_per_n + p.friction_bar * sat


def hydraulics(p: WinchParams, tension_n: float, speed_rps: float,
               valve_flow_rps: float) -> Hydraulics:
    """Pump and motor quantities at speed ``speed_rps`` under ``tension_n`` with the valve
    metering ``valve_flow_rps`` (its flow as a no-load speed, rps; module docstring)."""
    dp = motor_dp_bar(p, tension_n, speed_rps)
    q_port = p.motor_displacement_l * valve_flow_rps * _S_PER_MIN
    dp_in = dp if q_port > 0.0 else -dp if q_port < 0.0 else 0.0
    p_inlet = p.return_back_bar + (dp_in if dp_in > 0.0 else 0.0)
    p_pump = min(max(p_inlet + p.ls_margin_bar, p.standby_bar), p.relief_bar)
    q_pump = abs(q_port) + p.pilot_flow_lpm
    power_in = p_pump * q_pump * W_PER_BAR_LPM
    power_out = tension_n * speed_rps * p.line_per_rev_m
    return Hydraulics(q_port, p_pump, dp, power_in, power_out, q_pump,
                      power_in / (p.pump_vol_eff * p.pump_mech_eff))


def efficiency(power_out_w: float, power_in_w: float, losses_w: float | None = None) -> float:
    """``|P_out| / (|P_out| + L)``, L = the pump power that did not become line work
    (default ``P_in - max(P_out, 0)``, never below 0): ``P_out / P_in`` reeling in against the
    load, ``|P_out| / (|P_out| + P_in)`` reeling out with it assisting (module docstring).
    ``losses_w`` overrides L (e.g. a shaft-power balance); 0.0 when nothing moves."""
    loss = power_in_w - max(power_out_w, 0.0) if losses_w is None else losses_w
    loss = max(loss, 0.0)
    out = abs(power_out_w)
    return out / (out + loss) if out + loss > 0.0 else 0.0


def generator_efficiency(p: WinchParams, tension_n: float, speed_rps: float) -> float:
    """Reeling out with the load assisting, the other reading of the paper's figure (README,
    "The winch", results): the drive as a generator, the hydraulic power the motor returns at
    its loaded port, ``dp (D |omega| - C dp)``, over the line power ``F |v|`` that drives it
    (its friction and leakage are the losses; 0 when the leakage alone lets the load run
    faster). Not used by the plant or the sweep's default; ``efficiency_sweep(key=
    "generator_efficiency")`` puts it beside ours."""
    line_w = tension_n * abs(speed_rps) * p.line_per_rev_m
    if line_w <= 0.0:
        return 0.0
    dp = motor_dp_bar(p, tension_n, speed_rps)
    q_loaded = p.motor_displacement_l * abs(speed_rps) * _S_PER_MIN - p.motor_leak_lpm_per_bar * dp
    return max(0.0, dp * q_loaded * W_PER_BAR_LPM / line_w)


# ---------------------------------------------------------------------------- the plant
class WinchPlant:
    """Winch plant stepped once per 1 ms bench tick (see module docstring)."""

    def __init__(self, params: WinchParams = DEFAULT_WINCH, seed: int = 0) -> None:
        """At rest at angle 0, the valve chain settled at the neutral voltage."""
        self.params = params
        n = params.neutral_v
        self.solenoid_v: float = n  # x_f
        self.play_v: float = n  # y
        self.spool_v: float = n  # s
        self.speed_rps: float = 0.0
        self.angle_rev: float = 0.0
        self.valve_flow_rps: float = 0.0  # q: the valve's flow as a no-load speed (last substep)
        self.fault_load_n: float = 0.0  # sum of load-step faults
        self.spool_stuck: bool = False  # a spool-stuck fault holds the spool
        self.encoder_offset: int = 0  # sum of encoder-jump faults, counts
        self.tick: int = 0
        self._rng = np.random.default_rng(seed)
        self._noise: list[float] = []
        self._noise_idx = 0
        self._c = self._precompute(params)

    @staticmethod
    def _precompute(p: WinchParams) -> SubstepConstants:
        """Per-substep constants (floats only: the inner loop touches no numpy scalar)."""
        h = p.substep_s
        margin = p.ls_margin_bar
        return SubstepConstants(
            a_sol=-math.expm1(-h / p.solenoid_tau_s),
            r=p.play_half_width_v,
            a_spool=-math.expm1(-h / p.spool_tau_s),
            lo=p.deadband_lo_v,
            hi=p.deadband_hi_v,
            g1=p.gain_rps_per_v,
            knee=p.knee_v,
            q_knee=p.gain_rps_per_v * p.knee_v,
            g2=p.gain_beyond_knee_rps_per_v,
            q_cap=_q_cap(p),
            bar_per_n=p.bar_per_n,
            friction_bar=p.friction_bar,
            inv_eps=1.0 / FRICTION_EPS_RPS,
            leak_rps_per_bar=p.motor_leak_lpm_per_bar / (p.motor_displacement_l * _S_PER_MIN),
            dp_relief=p.relief_bar - p.return_back_bar - margin,
            inv_margin=1.0 / margin if margin > 0.0 else 0.0,
            a_motor=-math.expm1(-h / p.motor_tau_s),
            half_h=0.5 * h,
            supply=p.supply_v,
        )

    # ----------------------------------------------------------------- stepping
    @property
    def tension_n(self) -> float:
        """True line tension, N: static load + load steps, never below 0."""
        f = self.params.static_load_n + self.fault_load_n
        return f if f > 0.0 else 0.0

    def step_tick(self, valve_v: float) -> None:
        """Advance one bench tick (``params.substeps`` substeps) holding ``valve_v``."""
        c = self._c
        # locals: the loop below runs 10 000 times per simulated second
        a_sol, r, a_sp, lo, hi = c.a_sol, c.r, c.a_spool, c.lo, c.hi
        g1, knee, q_knee, g2, q_cap = c.g1, c.knee, c.q_knee, c.g2, c.q_cap
        fr, inv_eps, leak, a_m, hh = (c.friction_bar, c.inv_eps, c.leak_rps_per_bar,
                                      c.a_motor, c.half_h)
        dp_rel, inv_m = c.dp_relief, c.inv_margin
        dp_load = self.tension_n * c.bar_per_n
        v = float(valve_v)
        v = 0.0 if v < 0.0 else c.supply if v > c.supply else v
        xf, y, s = self.solenoid_v, self.play_v, self.spool_v
        w, ang = self.speed_rps, self.angle_rev
        stuck = self.spool_stuck
        for _ in range(self.params.substeps):
            xf += (v - xf) * a_sol
            if y < xf - r:
                y = xf - r
            elif y > xf + r:
                y = xf + r
            if not stuck:
                s += (y - s) * a_sp
            if s > hi:
                u = s - hi
                q = g1 * u if u <= knee else q_knee + g2 * (u - knee)
                if q > q_cap:
                    q = q_cap
            elif s < lo:
                u = lo - s
                q = -(g1 * u if u <= knee else q_knee + g2 * (u - knee))
                if q < -q_cap:
                    q = -q_cap
            else:
                q = 0.0
            x = w * inv_eps
            dp = dp_load + (fr if x >= 1.0 else -fr if x <= -1.0 else fr * x)
            if q != 0.0:
                dp_in = dp if q > 0.0 else -dp
                if dp_in > dp_rel:  # the pump at its limit: the meter-in loses its drop
                    q *= math.sqrt(max(0.0, 1.0 - (dp_in - dp_rel) * inv_m)) if inv_m else 0.0
            w_new = w + (q - leak * dp - w) * a_m
            ang += (w + w_new) * hh
            w = w_new
        self.solenoid_v, self.play_v, self.spool_v = xf, y, s
        self.speed_rps, self.angle_rev = w, ang
        self.valve_flow_rps = q
        self.tick += 1

    # ----------------------------------------------------------------- views and sensors
    @property
    def time_s(self) -> float:
        return self.tick * TICK_S

    @property
    def line_speed_m_s(self) -> float:
        """Line speed, m/s (+ reels in)."""
        return self.speed_rps * self.params.line_per_rev_m

    def hydraulics(self) -> Hydraulics:
        """Pump and motor quantities now (module-level :func:`hydraulics`)."""
        return hydraulics(self.params, self.tension_n, self.speed_rps, self.valve_flow_rps)

    def encoder_count(self) -> int:
        """floor(angle * cpr) + the encoder-jump offset."""
        return math.floor(self.angle_rev * self.params.encoder_cpr) + self.encoder_offset

    def _gauss(self) -> float:
        """Next standard-normal sample from the pre-generated block (refilled 4096 at a time)."""
        if self._noise_idx >= len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._noise_idx = 0
        z = self._noise[self._noise_idx]
        self._noise_idx += 1
        return z

    def sample_tension_n(self) -> float:
        """The load pin's reading, N: true tension + N(0, load_noise_n)."""
        return self.tension_n + self.params.load_noise_n * self._gauss()


# ---------------------------------------------------------------------------- experiments
def steady_state(valve_v: float, load_n: float, params: WinchParams = DEFAULT_WINCH,
                 settle_s: float = 1.0) -> dict[str, float]:
    """Run a fresh plant from rest at neutral to ``settle_s`` at a constant ``valve_v`` under a
    static ``load_n`` and report its speed, line speed, pressures, powers and efficiency."""
    p = dataclasses.replace(params, static_load_n=float(load_n))
    plant = WinchPlant(p)
    for _ in range(round(settle_s / TICK_S)):
        plant.step_tick(valve_v)
    return _report(plant.params, plant.tension_n, plant.speed_rps, plant.valve_flow_rps,
                   plant.spool_v)


def operating_point(line_speed_m_s: float, load_n: float,
                    params: WinchParams = DEFAULT_WINCH) -> dict[str, float]:
    """The steady state that runs the line at ``line_speed_m_s`` under ``load_n``, solved from
    the model's static relations (no simulation): the spool whose flow gives that speed after
    the leakage, the valve voltage reaching it from neutral (the play's offset r included),
    pressures, powers and efficiency. ``steady_state`` at that voltage gives the same."""
    p = params
    w = line_speed_m_s / p.line_per_rev_m
    dp = motor_dp_bar(p, load_n, w)
    q = w + p.motor_leak_lpm_per_bar * dp / (p.motor_displacement_l * _S_PER_MIN)
    spool = spool_for_flow_v(q, p)
    out = _report(p, load_n, w, q, spool)
    r = p.play_half_width_v
    out["valve_v"] = spool + r if q > 0.0 else spool - r if q < 0.0 else p.neutral_v
    return out


def _report(p: WinchParams, tension_n: float, speed_rps: float, valve_flow_rps: float,
            spool_v: float) -> dict[str, float]:
    h = hydraulics(p, tension_n, speed_rps, valve_flow_rps)
    eta = efficiency(h.power_out_w, h.power_in_w)
    return {"speed_rps": speed_rps, "line_speed_m_s": speed_rps * p.line_per_rev_m,
            "spool_v": spool_v, "tension_n": tension_n, "flow_lpm": h.flow_lpm,
            "pump_flow_lpm": h.pump_flow_lpm, "p_pump_bar": h.p_pump_bar,
            "p_load_bar": h.dp_bar, "power_in_w": h.power_in_w, "power_out_w": h.power_out_w,
            "shaft_power_w": h.shaft_power_w,
            "efficiency": eta,
            "generator_efficiency": (generator_efficiency(p, tension_n, speed_rps)
                                     if h.power_out_w < 0.0 else eta)}


#: The efficiency sweep's line speeds: +-0.25..3 m/s in 0.25 m/s steps (the paper's +-3 m/s).
SWEEP_SPEEDS_M_S = tuple(s * 0.25 * k for s in (-1.0, 1.0) for k in range(1, 13))


def efficiency_sweep(params: WinchParams = DEFAULT_WINCH,
                     line_speeds_m_s: Sequence[float] = SWEEP_SPEEDS_M_S,
                     loads_n: Sequence[float] = PAPER_LOADS_N,
                     key: str = "efficiency") -> np.ndarray:
    """Efficiency at every (load, line speed) of the grid, shape (loads, speeds): the paper's
    Fig. 8 (loads 1112, 2224, 4448, 8896 N; +-3 m/s), from :func:`operating_point`
    (``key="generator_efficiency"``: reeling out, :func:`generator_efficiency`)."""
    return np.array([[operating_point(v, f, params)[key] for v in line_speeds_m_s]
                     for f in loads_n])


def triangle_ramp(params: WinchParams = DEFAULT_WINCH, amplitude_v: float = 2.5,
                  period_s: float = 40.0, dither_v: float = 0.0, dither_hz: float = 100.0,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A quasi-static triangle of corrected voltage, 0 -> +A -> 0 -> -A -> 0 over ``period_s``,
    through the paper's dead-band correction, plus a sinusoidal dither of ``dither_v`` peak on
    the valve voltage, sampled per 1 ms tick (held within it). Returns (u_v, speed_rps) per
    tick (u at tick k, speed at tick k + 1: after the tick the command was held over)."""
    n = round(period_s / TICK_S)
    plant = WinchPlant(params, seed)
    u = np.empty(n)
    w = np.empty(n)
    quarter = n / 4.0
    for k in range(n):
        x = k / quarter  # 0..4
        uk = amplitude_v * (x if x <= 1.0 else 2.0 - x if x <= 3.0 else x - 4.0)
        v = corrected_to_valve_v(uk, params)
        if dither_v:
            v += dither_v * math.sin(2.0 * math.pi * dither_hz * k * TICK_S)
        plant.step_tick(v)
        u[k] = uk
        w[k] = plant.speed_rps
    return u, w


def hysteresis_width_v(u_v: np.ndarray, speed_rps: np.ndarray,
                       level: float = 0.5) -> tuple[float, float]:
    """Hysteresis widths (positive side, negative side), V, of a :func:`triangle_ramp`: the
    difference of corrected voltage between the branch leaving neutral and the one returning
    to it where the speed crosses ``level`` x that side's peak speed (mid speed)."""
    n = len(u_v)
    q = n // 4
    widths = []
    for sign, start in ((1.0, 0), (-1.0, 2 * q)):
        a = sign * speed_rps[start:start + 2 * q]
        uu = sign * u_v[start:start + 2 * q]
        target = level * a.max()
        i_out = int(np.argmax(a >= target))  # first crossing, leaving neutral
        i_back = len(a) - 1 - int(np.argmax(a[::-1] >= target))  # last, returning
        widths.append(_cross_u(uu, a, i_out - 1, target) - _cross_u(uu, a, i_back, target))
    return widths[0], widths[1]


def _cross_u(u: np.ndarray, a: np.ndarray, i: int, target: float) -> float:
    """u where a crosses ``target`` between samples i and i + 1 (linear interpolation)."""
    f = (target - a[i]) / (a[i + 1] - a[i])
    return float(u[i] + f * (u[i + 1] - u[i]))
