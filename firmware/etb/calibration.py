"""ETB calibration: every tunable parameter declared once, and the build into integer records.

A parameter is declared with its name, unit, default, allowed range and meaning; the README table
and ``hil run --set NAME=VALUE`` both come from ``PARAMS``. ``build_calibration`` turns physical
values into the frozen integer records the blocks use. It runs once before the first tick (on the
target: when the calibration image is built), so it may use floats; the tick never calls it.

Identified plant values. The ECU is calibrated as if the throttle body had been identified the
way the seed paper does it (spring by a quasi-static ramp, Stribeck friction by constant-
acceleration runs, ``G_th`` from a frequency response). Since the emulated body is the Bosch
DV-E5-class model of ``plant_emulator.etb_params``, the identified numbers are that model's
nominal values in the seed's current units (A, % of travel, s); 100 % of travel = 90 deg:

* ``G_th = b / (s^2 + a1 s + a0)`` with ``b = Km / J * 100/(pi/2) = 11611 %/s^2/A``,
  ``a1 = B/J = 4.190 1/s`` and ``a0 = k/J = 41.43 1/s^2`` (J 0.0021 kg m^2, B 0.0088 N m s/rad,
  Km 0.383 N m/A, k 0.087 N m/rad);
* preload ``0.396 N m / Km = 1.034 A``; Coulomb ``0.284 / Km = 0.742 A``; static
  ``1.3 * Fc = 0.964 A``; Stribeck velocity 0.7 %/s (seed alpha = [.45, .35, .7], digits lost);
* armature R 1.5 ohm, L 1.5 mH, back-EMF ``Kb * 100/(pi/2)``: 0.006016 V/(%/s).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from canlayer.timebase import TICK_HZ, TICK_S
from firmware.common.blocks.feedforward import InertiaFfParams
from firmware.common.blocks.filters import ALPHA_EXACT_MIN_Q15
from firmware.common.blocks.friction import FrictionParams
from firmware.common.blocks.pid import PidParams
from firmware.common.blocks.shaper import ShaperParams
from firmware.common.blocks.velocity import VelocityParams
from firmware.etb.blocks import CurrentPiParams, DualSensorParams, SpringFfParams

T_S = TICK_S


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    default: float
    lo: float
    hi: float
    doc: str


PARAMS: tuple[Param, ...] = (
    # identified linear dynamics G_th (current -> position)
    Param("gth_b", "%/s^2/A", 11611.0, 100.0, 1e6, "G_th gain b (identified)"),
    Param("gth_a1", "1/s", 4.190, 0.0, 1000.0, "G_th damping coefficient a1 (identified)"),
    Param("gth_a0", "1/s^2", 41.43, 0.0, 1e5, "G_th stiffness coefficient a0 (identified)"),
    # position loop design (seed section 3)
    Param("pos_bandwidth_hz", "Hz", 10.0, 0.5, 40.0,
          "crossover of the PID loop; the PID zeros cancel the G_th poles (seed: digit lost)"),
    Param("pos_phase_margin_deg", "deg", 75.0, 30.0, 89.0, "phase margin (seed: 75 deg)"),
    Param("pos_loop_delay_ms", "ms", 2.0, 0.0, 5.0,
          "delay the margin budget allows for (ZOH T/2 + current loop); sets the D filter"),
    Param("pos_i_enable", "-", 1.0, 0.0, 1.0, "0 disables the position integrator (P+D only)"),
    Param("i_limit_a", "A", 8.0, 0.5, 20.0, "current demand limit (stall current at 0.9 duty)"),
    # reference shaper
    Param("shaper_enable", "-", 1.0, 0.0, 1.0, "1 shapes the setpoint into a feasible motion"),
    Param("shaper_vmax_pct_s", "%/s", 1100.0, 10.0, 5000.0, "reference speed limit"),
    Param("shaper_acc_pct_s2", "%/s^2", 45000.0, 100.0, 1e6, "reference acceleration at rest"),
    Param("shaper_dec_pct_s2", "%/s^2", 38000.0, 100.0, 1e6,
          "reference braking limit (below the plant's capability: keeps overshoot < 5 %)"),
    # feed-forwards
    Param("ff_spring_k_a_pct", "A/%", 0.003568, 0.0, 0.1, "return spring stiffness"),
    Param("ff_preload_a", "A", 1.034, 0.0, 5.0, "spring preload at limp-home"),
    Param("ff_limp_home_pct", "%", 8.0, 0.0, 30.0, "limp-home position"),
    Param("ff_dynamic_enable", "-", 0.0, 0.0, 1.0,
          "1 feeds J*a + B*v of the reference forward (off: the seed's PID + compensator)"),
    # friction compensator
    Param("friction_mode", "-", 2.0, 0.0, 2.0, "0 off, 1 Coulomb Fc*sign(v), 2 full Stribeck"),
    Param("friction_fc_a", "A", 0.7415, 0.0, 5.0, "Coulomb friction Fc"),
    Param("friction_fs_a", "A", 0.964, 0.0, 5.0, "static friction Fs"),
    Param("friction_vs_pct_s", "%/s", 0.7, 0.01, 100.0, "Stribeck velocity vs"),
    Param("friction_v_db_pct_s", "%/s", 20.0, 0.0, 500.0,
          "velocity dead band (3 sigma of the estimate's noise)"),
    Param("friction_e_db_pct", "%", 0.1, 0.0, 10.0, "error dead band for the breakaway direction"),
    Param("vel_fric_tau_ms", "ms", 10.0, 0.5, 100.0, "filter of the friction velocity estimate"),
    # current loop
    Param("motor_r_ohm", "ohm", 1.5, 0.1, 20.0, "armature resistance (identified)"),
    Param("motor_l_mh", "mH", 1.5, 0.01, 50.0, "armature inductance (identified)"),
    Param("motor_kemf_v_pct_s", "V/(%/s)", 0.006016, 0.0, 0.1, "back-EMF constant"),
    Param("cur_pole", "-", 0.5, 0.0, 0.95,
          "closed-loop pole of the current loop (z); 0.5 leaves margin for one tick of delay"),
    Param("duty_max", "-", 0.9, 0.1, 1.0, "H-bridge duty limit (rusEFI caps at 90 %)"),
    # dual TPS
    Param("tps1_count_0", "count", 409.5, 0.0, 4095.0, "TPS1 count at 0 % (0.5 V of 5 V)"),
    Param("tps1_count_100", "count", 3685.5, 0.0, 4095.0, "TPS1 count at 100 % (4.5 V)"),
    Param("tps2_count_0", "count", 3685.5, 0.0, 4095.0, "TPS2 count at 0 % (falling)"),
    Param("tps2_count_100", "count", 409.5, 0.0, 4095.0, "TPS2 count at 100 %"),
    Param("tps_range_lo", "count", 205.0, 0.0, 4095.0, "below: short to ground (0.25 V)"),
    Param("tps_range_hi", "count", 3890.0, 0.0, 4095.0, "above: short to supply (4.75 V)"),
    Param("tps_plaus_pct", "%", 5.0, 0.5, 50.0, "TPS1/TPS2 disagreement limit (rusEFI: 5 %)"),
    Param("tps_plaus_ms", "ms", 20.0, 1.0, 1000.0, "disagreement debounce time"),
    # supervision
    Param("rx_timeout_periods", "-", 10.0, 2.0, 100.0,
          "cycle times without a valid frame before a received message times out (opendbc: 10)"),
    Param("init_valid_ms", "ms", 20.0, 1.0, 1000.0, "valid inputs needed to leave INIT"),
)

PARAM_BY_NAME = {p.name: p for p in PARAMS}


class CalibrationError(ValueError):
    pass


def resolve(overrides: Mapping[str, float] | None = None) -> dict[str, float]:
    """Physical calibration values: defaults with ``overrides`` applied and range-checked."""
    values = {p.name: p.default for p in PARAMS}
    for name, value in (overrides or {}).items():
        p = PARAM_BY_NAME.get(name)
        if p is None:
            raise CalibrationError(f"unknown calibration parameter {name!r}")
        if not (p.lo <= value <= p.hi) or math.isnan(value):
            raise CalibrationError(
                f"{name}={value:g} out of range [{p.lo:g}, {p.hi:g}] {p.unit}".rstrip()
            )
        values[name] = float(value)
    return values


def q(value: float, frac_bits: int) -> int:
    """Physical value to Q``frac_bits``, rounded half up (the firmware's rounding rule)."""
    return math.floor(value * (1 << frac_bits) + 0.5)


def alpha_q15(tau_s: float, what: str) -> int:
    """Backward-Euler first-order filter coefficient T/(tau+T) in Q15.

    Refuses a filter too slow for the filter state's resolution (``ALPHA_EXACT_MIN_Q15``)."""
    a = q(T_S / (tau_s + T_S), 15)
    if a < ALPHA_EXACT_MIN_Q15:
        raise CalibrationError(
            f"{what} time constant {tau_s * 1e3:.0f} ms is too slow for the fixed-point filter "
            f"(at most {T_S * 1e3 * ((1 << 15) / ALPHA_EXACT_MIN_Q15 - 1):.0f} ms)"
        )
    return a


@dataclass(frozen=True)
class PidDesign:
    kp_a_pct: float
    ki_a_pct_s: float
    kd_a_pct_per_s: float
    d_filter_tau_s: float


def design_pid(v: Mapping[str, float]) -> PidDesign:
    """PID whose two zeros cancel the poles of ``G_th`` (seed section 3).

    ``C(s) = Kd (s^2 + a1 s + a0) / s`` makes the loop ``L = Kd b / s`` times the derivative
    filter and the loop delay, so the crossover is ``wc = Kd b``. The phase margin left after
    the delay ``wc * t_d`` is spent on the derivative filter: ``atan(wc tau_f) = 90 deg - PM -
    wc t_d``.
    """
    wc = 2 * math.pi * v["pos_bandwidth_hz"]
    kd = wc / v["gth_b"]
    delay_rad = wc * v["pos_loop_delay_ms"] * 1e-3
    spare = math.pi / 2 - math.radians(v["pos_phase_margin_deg"]) - delay_rad
    tau_f = max(math.tan(max(spare, 0.0)) / wc, T_S / 2)
    return PidDesign(kd * v["gth_a1"], kd * v["gth_a0"], kd, tau_f)


@dataclass(frozen=True)
class EtbCal:
    values: Mapping[str, float]
    pid_design: PidDesign
    vel_d: VelocityParams
    vel_fric: VelocityParams
    shaper: ShaperParams
    pid: PidParams
    current: CurrentPiParams
    spring: SpringFfParams
    inertia: InertiaFfParams
    ff_dynamic_enable: int
    friction: FrictionParams
    tps: DualSensorParams
    i_limit_q10: int
    rx_timeout_periods: int
    init_valid_ticks: int


STRIBECK_TABLE_LEN = 33


def _stribeck_table(vs_pct_s: float) -> tuple[int, tuple[int, ...]]:
    """Table of exp(-(v/vs)^2) in Q15 over |v| (%/s Q8) up to ~3 vs (where it is < 1e-4)."""
    span_q8 = 3.0 * vs_pct_s * 256
    dx_log2 = max(0, math.ceil(math.log2(span_q8 / (STRIBECK_TABLE_LEN - 1))))
    dx = 1 << dx_log2
    tab = tuple(
        q(math.exp(-((i * dx / 256.0) / vs_pct_s) ** 2), 15) for i in range(STRIBECK_TABLE_LEN)
    )
    return dx_log2, tab


def build_calibration(overrides: Mapping[str, float] | None = None) -> EtbCal:
    v = resolve(overrides)
    d = design_pid(v)
    i_lim = q(v["i_limit_a"], 10)
    per_tick = 1.0 / TICK_HZ
    shaper = ShaperParams(
        enabled=int(v["shaper_enable"]),
        vmax_q22=q(v["shaper_vmax_pct_s"] * per_tick, 22),
        acc_q22=q(v["shaper_acc_pct_s2"] * per_tick * per_tick, 22),
        dec_q22=q(v["shaper_dec_pct_s2"] * per_tick * per_tick, 22),
    )
    pid = PidParams(
        kp_q16=q(d.kp_a_pct, 16),
        ki_t_q32=q(d.ki_a_pct_s * T_S, 32),
        kd_q20=q(d.kd_a_pct_per_s, 20),
        i_enable=int(v["pos_i_enable"]),
        out_min_q10=-i_lim,
        out_max_q10=i_lim,
    )
    a = math.exp(-T_S * v["motor_r_ohm"] / (v["motor_l_mh"] * 1e-3))
    # Closed-loop pole z = 1 - Kp (1 - a) / R for the cancelled loop Kp (1-a) / (R (z-1)).
    kp_i = (1.0 - v["cur_pole"]) * v["motor_r_ohm"] / (1.0 - a)
    current = CurrentPiParams(
        kp_q12=q(kp_i * a, 12),
        ki_q12=q(kp_i * (1.0 - a), 12),
        kemf_q20=q(v["motor_kemf_v_pct_s"], 20),
        duty_max_q15=q(v["duty_max"], 15),
    )
    spring = SpringFfParams(
        k_q16=q(v["ff_spring_k_a_pct"], 16),
        preload_q10=q(v["ff_preload_a"], 10),
        lh_q8=q(v["ff_limp_home_pct"], 8),
        band_log2=6,  # 0.25 % of travel: below the TPS noise of 2 counts
    )
    inertia = InertiaFfParams(
        j_q24=q(1.0 / v["gth_b"], 24), b_q24=q(v["gth_a1"] / v["gth_b"], 24)
    )
    dx_log2, tab = _stribeck_table(v["friction_vs_pct_s"])
    friction = FrictionParams(
        mode=int(v["friction_mode"]),
        fc_q10=q(v["friction_fc_a"], 10),
        fs_q10=q(v["friction_fs_a"], 10),
        v_db_q8=q(v["friction_v_db_pct_s"], 8),
        e_db_q8=q(v["friction_e_db_pct"], 8),
        table_dx_log2=dx_log2,
        stribeck_q15=tab,
    )

    def line(c0: float, c100: float) -> tuple[int, int]:
        return q(c0, 0), q(100.0 * 256 / (c100 - c0), 16)

    c0_1, g1 = line(v["tps1_count_0"], v["tps1_count_100"])
    c0_2, g2 = line(v["tps2_count_0"], v["tps2_count_100"])
    tps = DualSensorParams(
        c0_1=c0_1,
        gain1_q16=g1,
        c0_2=c0_2,
        gain2_q16=g2,
        range_lo=q(v["tps_range_lo"], 0),
        range_hi=q(v["tps_range_hi"], 0),
        plaus_q8=q(v["tps_plaus_pct"], 8),
        plaus_ticks=q(v["tps_plaus_ms"], 0),
    )
    return EtbCal(
        values=v,
        pid_design=d,
        vel_d=VelocityParams(alpha_q15(d.d_filter_tau_s, "derivative filter (PID design)")),
        vel_fric=VelocityParams(alpha_q15(v["vel_fric_tau_ms"] * 1e-3, "vel_fric_tau_ms")),
        shaper=shaper,
        pid=pid,
        current=current,
        spring=spring,
        inertia=inertia,
        ff_dynamic_enable=int(v["ff_dynamic_enable"]),
        friction=friction,
        tps=tps,
        i_limit_q10=i_lim,
        rx_timeout_periods=q(v["rx_timeout_periods"], 0),
        init_valid_ticks=q(v["init_valid_ms"], 0),
    )
