"""ETB calibration: every tunable parameter declared once, and the build into integer records.

Every parameter is declared with ``canlayer.params`` (kind, default, range or
choices, group, meaning); ``hil params`` and ``hil run --set NAME=VALUE`` both come from
``PARAMS``, which also holds the cross-parameter rules (TPS band and calibration points,
Fc <= Fs). ``build_calibration`` turns physical values into the frozen integer records the
blocks use. It runs once before the first tick (on the target: when the calibration image is
built), so it may use floats; the tick never calls it.

Identified plant values. The ECU is calibrated as if the throttle body had been identified the
way the seed paper does it (spring by a quasi-static ramp, Stribeck friction by constant-
acceleration runs, ``G_th`` from a frequency response). Since the emulated body is the Bosch
DV-E5-class model of ``plant_emulator.etb.params``, the identified numbers are that model's
nominal values in the seed's current units (A, % of travel, s); 100 % of travel = 90 deg:

* ``G_th = b / (s^2 + a1 s + a0)`` with ``b = Km / J * 100/(pi/2) = 7214 %/s^2/A``,
  ``a1 = B/J = 2.604 1/s`` and ``a0 = k/J = 25.74 1/s^2`` (J 3.38e-3 kg m^2 = plate 2.1e-3 +
  20^2 * rotor 3.2e-6 [Loh et al. 2013], B 0.0088 N m s/rad, Km 0.383 N m/A, k 0.087 N m/rad);
* preload ``0.396 N m / Km = 1.034 A``; Coulomb ``0.284 / Km = 0.742 A``; static
  ``1.3 * Fc = 0.964 A``; Stribeck velocity 0.7 %/s (seed alpha = [.45, .35, .7], digits lost);
* armature R 1.5 ohm, L 1.5 mH, back-EMF ``Kb * 100/(pi/2)``: 0.006016 V/(%/s).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from canlayer.intwidth import I16, I32, RecordError, check_record
from canlayer.params import (
    CalibrationError,
    Param,
    ParamSet,
    Rule,
    at_most,
    enum,
    flag,
    integer,
    less_than,
    not_equal,
    real,
    within,
)
from canlayer.timebase import TICK_HZ, TICK_S
from firmware.common.blocks.feedforward import InertiaFfParams
from firmware.common.blocks.filters import ALPHA_EXACT_MIN_Q15
from firmware.common.blocks.friction import FRICTION_MODES, FrictionParams
from firmware.common.blocks.pid import PidParams
from firmware.common.blocks.rls import RlsParams
from firmware.common.blocks.shaper import ShaperParams
from firmware.common.blocks.svf import SvfParams
from firmware.common.blocks.velocity import VelocityParams
from firmware.common.qformat import q
from firmware.common.secoc_cal import SECOC_PARAMS, SecOcCal, secoc_cal
from firmware.etb.adapt import FrictionAdaptParams
from firmware.etb.blocks import CurrentPiParams, DualSensorParams, SpringFfParams

T_S = TICK_S
TPS_MIN_SPAN_COUNTS = 1000  # of 4095: the 0.5..4.5 V default spans 3276


PLANT = "plant model"
POS = "position loop"
SHAPER = "shaper"
FF = "feed-forward"
FRICTION = "friction"
ADAPT = "adaptation"
CURRENT = "current loop"
SENSORS = "sensors"
SUPERVISION = "supervision"

_DECLARATIONS: tuple[Param, ...] = (
    # ---------------------------------------------------------------- identified G_th
    real("gth_b", "%/s^2/A", 7214.0, 100.0, 1e6, PLANT,
         "G_th = b / (s^2 + a1 s + a0) (current -> position): gain b = Km/J * 100/(pi/2) "
         "= 0.383/3.38e-3 * 63.66 (DV-E5 Km; J = plate 2.1e-3 + 20^2 rotor 3.2e-6 kg m^2, "
         "Loh et al. 2013; 100 % = 90 deg). Sets Kd = wc/b of the position PID and J = 1/b "
         "of the inertia feed-forward."),
    real("gth_a1", "1/s", 2.604, 0.0, 1000.0, PLANT,
         "G_th damping coefficient a1 = B/J = 0.0088/3.38e-3 (DV-E5 viscous friction). Sets "
         "Kp = Kd a1 and B = a1/b of the inertia feed-forward."),
    real("gth_a0", "1/s^2", 25.74, 0.0, 1e5, PLANT,
         "G_th stiffness coefficient a0 = k/J = 0.087/3.38e-3 (DV-E5 return spring). Sets "
         "Ki = Kd a0."),
    # ---------------------------------------------------------------- position loop
    real("pos_bandwidth_hz", "Hz", 10.0, 0.5, 40.0, POS,
         "Crossover fc of the position loop; the PID's two zeros cancel the G_th poles, so "
         "L = Kd b / s and Kd = 2 pi fc / b (seed section 3; its digit is lost, 10 Hz "
         "assumed)."),
    real("pos_phase_margin_deg", "deg", 75.0, 30.0, 89.0, POS,
         "Phase margin PM of the position loop (seed: 75 deg). The derivative filter gets "
         "what the delay leaves: atan(wc tau_f) = 90 deg - PM - wc t_d."),
    real("pos_loop_delay_ms", "ms", 2.0, 0.0, 5.0, POS,
         "Delay t_d the margin budget allows for (ZOH T/2 plus the current loop); with PM it "
         "sets the derivative filter tau_f."),
    flag("pos_i_enable", 1, POS,
         "Position integrator Ki = Kd a0 on; 0 leaves the P+D loop of the seed's "
         "'failure of the proportional term' experiment (a friction boundary remains)."),
    real("i_limit_a", "A", 8.0, 0.5, 20.0, POS,
         "Current demand limit of the PID output (anti-windup saturation): the stall current "
         "at the duty limit, 0.9 * 13.5 V / 1.5 ohm = 8.1 A."),
    # ---------------------------------------------------------------- reference shaper
    flag("shaper_enable", 1, SHAPER,
         "Square-root shaper turns the demand into a feasible reference r, v_ref, a_ref; "
         "0 feeds the raw demand to the loop (v_ref = a_ref = 0)."),
    real("shaper_vmax_pct_s", "%/s", 1100.0, 10.0, 5000.0, SHAPER,
         "Reference speed limit. The plate's free speed at 0.9 duty is about 1400 %/s against "
         "spring and friction (1850 %/s unloaded, Km 0.9 Vbat/R / (Km Kb/R + B)); 1100 %/s "
         "leaves about 2 V of the 12.15 V for the current loop. Independent of J."),
    real("shaper_acc_pct_s2", "%/s^2", 40000.0, 100.0, 1e6, SHAPER,
         "Reference acceleration. The motor at i_limit_a from rest, spring and friction "
         "against, gives b (8 - 1.29 - 0.74) = 43,000 %/s^2 at 80 % (44,900 at 10 %); 40,000 "
         "keeps 0.4 A for the loop. Back-EMF cuts the drive at speed, so the end of a long "
         "acceleration saturates the duty whatever this is."),
    real("shaper_dec_pct_s2", "%/s^2", 50000.0, 100.0, 1e6, SHAPER,
         "Reference braking limit. Braking a closing move near 80 % (spring against, friction "
         "helping) gives b (8 - 1.29 + 0.74) = 53,700 %/s^2; an opening move brakes at "
         "72,000. The shaper is symmetric, so 50,000 keeps 0.5 A of the closing case."),
    # ---------------------------------------------------------------- feed-forwards
    real("ff_spring_k_a_pct", "A/%", 0.003568, 0.0, 0.1, FF,
         "Return spring stiffness in current units: k/Km * (pi/2)/100 = 0.087/0.383 * "
         "0.0157 (DV-E5); applied to the reference about limp-home."),
    real("ff_preload_a", "A", 1.034, 0.0, 5.0, FF,
         "Spring preload at limp-home: 0.396 N m / Km (DV-E5); its sign flips across "
         "limp-home with a 0.25 % ramp."),
    real("ff_limp_home_pct", "%", 8.0, 0.0, 30.0, FF,
         "Limp-home position (spring neutral), 8 % = 7.2 deg of a 90 deg body (typical "
         "6..10 deg)."),
    flag("ff_dynamic_enable", 0, FF,
         "Feeds J a_ref + B v_ref = (a_ref + a1 v_ref)/b of the reference forward; off by "
         "default, so the loop is the seed's PID plus friction compensator."),
    # ---------------------------------------------------------------- friction compensator
    enum("friction_mode", FRICTION_MODES, "stribeck", FRICTION,
         "Friction compensator: off; coulomb Fc sign(v); stribeck sign(v) (Fc + (Fs - Fc) "
         "exp(-(v/vs)^2)) from a 33-point table; adaptive: the same curve with the online "
         "estimates of Fc and Fs, and the estimated preload in the spring feed-forward "
         "(needs adapt_enable). `hil run --compensation` sets it too (an explicit --set "
         "friction_mode wins)."),
    real("friction_fc_a", "A", 0.7415, 0.0, 5.0, FRICTION,
         "Coulomb friction Fc in current units: 0.284 N m / Km (DV-E5)."),
    real("friction_fs_a", "A", 0.964, 0.0, 5.0, FRICTION,
         "Static (breakaway) friction Fs = 1.3 Fc (seed's identified Fs/Fc = .45/.35); at "
         "least friction_fc_a."),
    real("friction_vs_pct_s", "%/s", 0.7, 0.01, 100.0, FRICTION,
         "Stribeck velocity vs (seed alpha = [.45, .35, .7], unit lost; read as %/s). The "
         "table spans 3 vs, where exp(-(v/vs)^2) < 1e-4."),
    real("friction_v_db_pct_s", "%/s", 20.0, 0.0, 500.0, FRICTION,
         "Velocity dead band: below it the direction comes from v_ref, then from the error; "
         "3 sigma of the noise of the vel_fric_tau_ms-filtered velocity estimate."),
    real("friction_e_db_pct", "%", 0.1, 0.0, 10.0, FRICTION,
         "Position-error dead band for the breakaway direction at rest (about 3 TPS "
         "counts); inside it no compensation."),
    real("vel_fric_tau_ms", "ms", 10.0, 0.5, 100.0, FRICTION,
         "Time constant of the first-order filter on position differences feeding the "
         "compensator: alpha = T/(tau + T) in Q15; a filter so slow that alpha leaves the "
         "filter's exact region is refused."),
    # ---------------------------------------------------------------- online estimation
    flag("adapt_enable", 1, ADAPT,
         "Online friction and preload estimation (seed section 4: observer If = Q(s)(I - "
         "G_th^-1 theta) and RLS); its estimates are in ETB_ADAPT whatever the compensator."),
    enum("adapt_model", ("simplified", "stribeck"), "simplified", ADAPT,
         "Regressor: simplified [sign(v), s_lh] for [Fc, Ic] (seed eq. 10, its "
         "recommendation), or stribeck [(1-w) sign(v), s_lh, w sign(v)] for [Fc, Ic, Fs], "
         "w = exp(-(v/friction_vs_pct_s)^2) with the assumed vs (biased if vs is wrong, and "
         "Fs unobservable when vs is inside adapt_v_db_pct_s)."),
    enum("adapt_init", ("calibration", "zero"), "calibration", ADAPT,
         "Initial estimates: the calibration's friction_fc_a, ff_preload_a, friction_fs_a, "
         "or zero (no friction knowledge)."),
    real("adapt_q_hz", "Hz", 20.0, 2.0, 100.0, ADAPT,
         "Corner of the observer's low-pass Q(s) = wq^2/(s^2 + 1.4 wq s + wq^2), the same on "
         "the current and the position path; 2x the loop bandwidth, so If follows the "
         "friction's direction changes within adapt_hold_ms."),
    real("adapt_hold_ms", "ms", 50.0, 1.0, 1000.0, ADAPT,
         "Updates only after this long with the same directions (speed beyond the dead band, "
         "side of limp-home): Q's settling time 4/(0.7 wq) = 45 ms at 20 Hz, after which Q "
         "applied to the regressors is the regressors."),
    real("adapt_v_db_pct_s", "%/s", 20.0, 0.0, 1000.0, ADAPT,
         "Velocity dead band of the estimator on Q's filtered speed (seed section 4.3: noise "
         "through sign(v) near zero biases Fc); as friction_v_db_pct_s."),
    real("adapt_memory_s", "s", 3.0, 0.05, 600.0, ADAPT,
         "RLS forgetting: lambda = 1 - T/memory per update; shorter re-converges faster after "
         "a friction change, longer averages more noise."),
    real("adapt_p0", "-", 1.0, 1e-6, 1.0, ADAPT,
         "Initial diagonal of P (dimensionless: estimates and If share the unit A); 1 lets "
         "the first updates move the estimates by about the prediction error."),
    real("adapt_p_max", "-", 1.0, 1e-6, 1.0, ADAPT,
         "Upper clamp of P's diagonal (no covariance windup on non-exciting data)."),
    real("adapt_p_min", "-", 1e-6, 1e-9, 1e-3, ADAPT,
         "Lower clamp of P's diagonal (the gain never collapses to zero)."),
    real("adapt_trace_max", "-", 1.0, 1e-6, 3.0, ADAPT,
         "Forgetting is frozen while trace(P) is above this (REFERENCE section 6)."),
    real("adapt_bound_a", "A", 3.9, 0.1, 3.99, ADAPT,
         "Parameter bounds: every estimate stays in [0, bound] (ETB_ADAPT carries 0..4 A)."),
    real("adapt_out_tau_ms", "ms", 200.0, 1.0, 250.0, ADAPT,
         "Low-pass on the estimates before the compensator and feed-forward use them (seed "
         "section 4.4: adaptation far below the loop bandwidth, 0.8 Hz against 10 Hz)."),
    real("adapt_fs_ratio", "-", 1.3, 1.0, 3.0, ADAPT,
         "Simplified model: Fs = ratio x Fc for the adaptive compensator's Stribeck curve "
         "(the seed's identified Fs/Fc = .45/.35)."),
    real("adapt_edge_pct", "%", 2.0, 0.0, 20.0, ADAPT,
         "No update within this distance of an end stop (the stop's force is not in the "
         "model)."),
    real("adapt_lh_band_pct", "%", 1.0, 0.1, 10.0, ADAPT,
         "No update within this distance of limp-home, where the preload's sign flips."),
    # ---------------------------------------------------------------- current loop
    real("motor_r_ohm", "ohm", 1.5, 0.1, 20.0, CURRENT,
         "Armature resistance R incl. the bridge (identified; DV-E5 1.5 ohm). With L it "
         "sets the cancelled pole a = exp(-T R/L)."),
    real("motor_l_mh", "mH", 1.5, 0.01, 50.0, CURRENT,
         "Armature inductance L (identified; DV-E5 1.5 mH, L/R = 1 ms)."),
    real("motor_kemf_v_pct_s", "V/(%/s)", 0.006016, 0.0, 0.1, CURRENT,
         "Back-EMF constant for the v_ref feed-forward: Kb * (pi/2)/100 = 0.383 * 0.0157 "
         "(DV-E5 Kb = Km)."),
    real("cur_pole", "-", 0.5, 0.0, 0.95, CURRENT,
         "Closed-loop pole z of the current PI (zero on the armature pole): Kp = (1 - z) R / "
         "(1 - a); 0.5 leaves margin for one tick of transport delay in realtime mode."),
    real("duty_max", "-", 0.9, 0.1, 1.0, CURRENT,
         "H-bridge duty limit, as a fraction of full duty (rusEFI caps at 90 %)."),
    # ---------------------------------------------------------------- dual TPS
    real("tps1_count_0", "count", 409.5, 0.0, 4095.0, SENSORS,
         "TPS1 count at 0 % (rising): 0.5 V / 5 V * 4095 (usual 0.5..4.5 V pot band). A "
         "calibration point, so half counts are meaningful; inside [tps_range_lo, "
         "tps_range_hi]."),
    real("tps1_count_100", "count", 3685.5, 0.0, 4095.0, SENSORS,
         "TPS1 count at 100 %: 4.5 V / 5 V * 4095; must differ from tps1_count_0 (gain = "
         "100 % / (count_100 - count_0))."),
    real("tps2_count_0", "count", 3685.5, 0.0, 4095.0, SENSORS,
         "TPS2 count at 0 % (falling, opposite slope for the plausibility check): 4.5 V."),
    real("tps2_count_100", "count", 409.5, 0.0, 4095.0, SENSORS,
         "TPS2 count at 100 %: 0.5 V; must differ from tps2_count_0."),
    integer("tps_range_lo", "count", 205, 0, 4095, SENSORS,
            "Lowest valid count, 0.25 V / 5 V * 4095 = 204.75; below it a short to ground or "
            "an open wire (DTC)."),
    integer("tps_range_hi", "count", 3890, 0, 4095, SENSORS,
            "Highest valid count, 4.75 V / 5 V * 4095 = 3890.25; above it a short to supply "
            "(DTC)."),
    real("tps_plaus_pct", "%", 5.0, 0.5, 50.0, SENSORS,
         "TPS1/TPS2 disagreement limit (rusEFI: 5 %); longer than tps_plaus_ms goes to LIMP "
         "with TPS_PLAUSIBILITY."),
    integer("tps_plaus_ms", "ms", 20, 1, 1000, SENSORS,
            "Disagreement debounce: TPS_PLAUSIBILITY is set after more than this many 1 ms "
            "ticks of disagreement in a row."),
    # ---------------------------------------------------------------- supervision
    integer("rx_timeout_periods", "-", 10, 2, 100, SUPERVISION,
            "A received message times out after this many of its cycle times without an "
            "accepted frame (opendbc: 10), e.g. 10 ms for the 1 ms frames."),
    integer("init_valid_ms", "ms", 20, 1, 1000, SUPERVISION,
            "Time of valid inputs needed to leave INIT for RUN."),
    *SECOC_PARAMS,
)

PARAMS = ParamSet(
    _DECLARATIONS,
    rules=(
        less_than("tps_range_lo", "tps_range_hi"),
        not_equal("tps1_count_0", "tps1_count_100", "equal counts give TPS1 no slope"),
        not_equal("tps2_count_0", "tps2_count_100", "equal counts give TPS2 no slope"),
        # A pot spanning fewer counts resolves less than 0.1 % per count, and its gain (100 %
        # Q8 per count, Q16) would grow past what the firmware's 32-bit gain holds near 0 span.
        *(Rule((a, b), lambda x, y: abs(y - x) >= TPS_MIN_SPAN_COUNTS,
               f"{{{a}}} and {{{b}}} must be at least {TPS_MIN_SPAN_COUNTS} counts apart")
          for a, b in (("tps1_count_0", "tps1_count_100"), ("tps2_count_0", "tps2_count_100"))),
        *(within(n, "tps_range_lo", "tps_range_hi", "a calibration point must be a valid count")
          for n in ("tps1_count_0", "tps1_count_100", "tps2_count_0", "tps2_count_100")),
        at_most("friction_fc_a", "friction_fs_a", "static friction is at least Coulomb"),
        at_most("adapt_p_min", "adapt_p0", "P starts inside its clamps"),
        at_most("adapt_p0", "adapt_p_max", "P starts inside its clamps"),
    ),
)


def resolve(overrides: Mapping[str, object] | None = None) -> dict[str, float | int]:
    """Physical calibration values: defaults with ``overrides`` parsed, typed and checked.

    Values may be numbers or strings (``--set NAME=VALUE`` passes the text); flags resolve to
    0/1, ``friction_mode`` to its index, ``int`` parameters to ``int``, the rest to ``float``.
    """
    return PARAMS.resolve(overrides)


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


def design_pid(v: Mapping[str, float | int]) -> PidDesign:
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
    """The integer calibration the ECU's tick reads: parameter records and ints only.

    Every field of every record is an ``int`` of its declared width, checked when it is built
    (``canlayer.intwidth.check_record``): a float or an out-of-width value is refused there and
    cannot reach the tick. The physical values and the PID design stay offline
    (:func:`design`)."""

    vel_d: VelocityParams
    vel_fric: VelocityParams
    shaper: ShaperParams
    pid: PidParams
    current: CurrentPiParams
    spring: SpringFfParams
    inertia: InertiaFfParams
    ff_dynamic_enable: bool
    friction: FrictionParams
    adapt: FrictionAdaptParams
    tps: DualSensorParams
    i_limit_q10: I16
    rx_timeout_periods: I32
    init_valid_ticks: I32
    secoc: SecOcCal


@dataclass(frozen=True)
class EtbDesign:
    """The offline side of a calibration: resolved physical values and the PID design."""

    values: Mapping[str, float | int]
    pid: PidDesign


def design(overrides: Mapping[str, object] | None = None) -> EtbDesign:
    v = resolve(overrides)
    return EtbDesign(v, design_pid(v))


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


ADAPT_Q_ZETA = 0.7  # damping of the observer's Q(s): no overshoot to speak of (4.6 %)


def _adapt_params(v: Mapping[str, float | int], friction: FrictionParams) -> FrictionAdaptParams:
    """Observer gains ``g = 1/(b T^2), a1/(b T), a0/b`` from the calibration's ``G_th``, the
    low-pass ``Q``, the gate and the RLS (``firmware.etb.adapt``)."""
    wq_t = 2 * math.pi * v["adapt_q_hz"] * T_S
    stribeck = v["adapt_model"] == 1
    n = 3 if stribeck else 2
    lam = 1.0 - T_S / v["adapt_memory_s"]
    bound = q(v["adapt_bound_a"], 24)
    if v["adapt_init"] == 0:  # calibration
        init = (v["friction_fc_a"], v["ff_preload_a"], v["friction_fs_a"])
    else:
        init = (0.0, 0.0, 0.0)
    fc0, ic0, fs0 = (min(q(x, 24), bound) for x in init)
    b = v["gth_b"]
    return FrictionAdaptParams(
        enable=int(v["adapt_enable"]),
        svf=SvfParams(c1_q24=q(wq_t * wq_t, 24), c2_q24=q(2 * ADAPT_Q_ZETA * wq_t, 24)),
        g2_q16=q(1.0 / (b * T_S * T_S), 16),
        g1_q24=q(v["gth_a1"] / (b * T_S), 24),
        g0_q32=q(v["gth_a0"] / b, 32),
        lh_q8=q(v["ff_limp_home_pct"], 8),
        lh_band_q8=q(v["adapt_lh_band_pct"], 8),
        pos_lo_q8=q(v["adapt_edge_pct"], 8),
        pos_hi_q8=q(100.0 - v["adapt_edge_pct"], 8),
        v_db_q24=q(v["adapt_v_db_pct_s"] * T_S, 24),
        hold_ticks=max(1, q(v["adapt_hold_ms"], 0)),
        stribeck=int(stribeck),
        table_dx_log2=friction.table_dx_log2,
        stribeck_q15=friction.stribeck_q15,
        rls=RlsParams(
            n=n,
            lambda_q30=q(lam, 30),
            inv_lambda_q30=q(1.0 / lam, 30),
            p0_q30=q(v["adapt_p0"], 30),
            p_min_q30=q(v["adapt_p_min"], 30),
            p_max_q30=q(v["adapt_p_max"], 30),
            trace_max_q30=q(v["adapt_trace_max"], 30),
            theta_lo_q24=(0,) * n,
            theta_hi_q24=(bound,) * n,
        ),
        init_q24=(fc0, ic0, fs0),
        out_alpha_q15=alpha_q15(v["adapt_out_tau_ms"] * 1e-3, "adapt_out_tau_ms"),
        fs_ratio_q12=q(v["adapt_fs_ratio"], 12),
    )


def build_calibration(overrides: Mapping[str, object] | None = None) -> EtbCal:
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
        # planned plate velocity: v_ref through the closed loop wc/(s + wc) of the PID design
        # (tau = 1/wc = 15.9 ms at 10 Hz); below ~0.63 Hz the filter's slowest exact setting
        plan_alpha_q15=max(q(T_S / (1.0 / (2 * math.pi * v["pos_bandwidth_hz"]) + T_S), 15),
                           ALPHA_EXACT_MIN_Q15),
    )

    adapt = _adapt_params(v, friction)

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
    cal = EtbCal(
        vel_d=VelocityParams(alpha_q15(d.d_filter_tau_s, "derivative filter (PID design)")),
        vel_fric=VelocityParams(alpha_q15(v["vel_fric_tau_ms"] * 1e-3, "vel_fric_tau_ms")),
        shaper=shaper,
        pid=pid,
        current=current,
        spring=spring,
        inertia=inertia,
        ff_dynamic_enable=int(v["ff_dynamic_enable"]),
        friction=friction,
        adapt=adapt,
        tps=tps,
        i_limit_q10=i_lim,
        rx_timeout_periods=int(v["rx_timeout_periods"]),
        init_valid_ticks=q(v["init_valid_ms"], 0),
        secoc=secoc_cal(v),
    )
    try:
        check_record(cal, "EtbCal")
    except RecordError as exc:
        raise CalibrationError(f"the calibration does not fit the firmware's widths: {exc}") \
            from None
    return cal
