"""Winch calibration: every tunable parameter declared once, and the build into integer records.

Declared with ``canlayer.params`` like the throttle's (``hil params winch``, ``--set``,
``--cal FILE.toml``); ``build_calibration`` turns the physical values into the frozen integer
records of ``firmware/winch/blocks.py``. It runs once before the first tick (on the target:
when the calibration image is built), so it may use floats; the tick never calls it.

Sources (seed: proportional-valve-winch-heave-mpc.txt; REFERENCE section 3):

* [PAPER] the seed paper: Kp = 8 V/rev (Table I), the dead band 4.37..7.12 V (the first digit
  of 4.37 was lost), the linear range +-1.68 V (leading digit partly lost) and the example
  "-2 V linear demand meant -3.6 rps but gave -4.8 rps" (so 1.8 rps/V linear and, beyond the
  knee, (4.8 - 1.8 * 1.68) / (2 - 1.68) = 5.55 rps/V), the 0.2 s set-point delay, the
  0.446 m drum, the 0.3 V peak dither.
* [ASSUMED] the values whose digits the transcription lost: Ti and Td of Table I (printed
  "1 3 [min]" and "1 4 [min]"), the dither frequency (printed " Hz"), each with its reason.
* [MEASURED] ``hil characterize winch gain|deadband`` measures the valve on the emulated plant
  and writes the dead band and gain curve into a calibration file (these defaults are the
  paper's numbers, which the emulated valve reproduces); ``hil identify winch`` measures the
  prediction model (gain and time constant from corrected voltage to speed) the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from canlayer.intwidth import I32, U32, RecordError, check_record
from canlayer.params import CalibrationError, Param, ParamSet, enum, flag, integer, less_than, real
from canlayer.timebase import TICK_HZ, TICK_S
from firmware.common.blocks.fft import FftParams
from firmware.common.blocks.fgm import FgmParams
from firmware.common.blocks.rls import RlsParams
from firmware.common.qformat import q
from firmware.common.secoc_cal import SECOC_PARAMS, SecOcCal, secoc_cal
from firmware.winch.blocks import (
    DeadBandParams,
    DelayParams,
    DitherParams,
    EncoderParams,
    GainCorrParams,
    WinchPidParams,
)
from firmware.winch.mpc_design import Z_FRAC, MpcDesignError, MpcSpec, ThetaRange, design
from firmware.winch.predict import SLOPE_MS, TABLE_BACK_MS, TABLE_STEP_MS, TASK_MS, PredictParams

SETPOINT = "set point"
PID = "PID"
VALVE = "valve"
LINEARIZE = "linearization"
DITHER = "dither"
TEST = "actuator test"
MODEL = "prediction model"
PREDICT = "heave prediction"
SUPERVISION = "supervision"

CONTROL_MODES = ("heave", "ramp_test")
CONTROLLERS = ("pid", "mpc")
CONTROLLER_PID, CONTROLLER_MPC = 0, 1
PREVIEWS = ("hold", "linear", "predict")
PREVIEW_HOLD, PREVIEW_LINEAR, PREVIEW_PREDICT = 0, 1, 2
MPC_STEP_MS = 10  # the MPC's step (the paper's 10 ms): it solves every 10th tick
MPC_E_MAX_REV = 8.0  # reference errors over the horizon the MPC's words are proven for
MODE_HEAVE, MODE_RAMP_TEST = 0, 1
GAIN_AXIS_V = 4.0  # the gain table spans linear-model voltages of +-4 V ...
GAIN_DX_LOG2 = 8  # ... every 2**8 Q12 = 62.5 mV: 129 points (the knee falls between two)
SINE_TABLE_LEN = 256  # the dither's and the heave prediction's table: phase >> 24
PREDICT_PEAK_FLOOR_LOG2 = 6  # a spectral peak below 1/64 of the strongest's power (1/8 of
# its amplitude) is leakage or noise, not a wave mode worth a regressor
PREDICT_MIN_HZ = 0.04  # no wave mode slower than 25 s (ship heave: periods of 3 to 25 s); a
# partly filled window's leakage puts spurious peaks in the lowest bins
PREDICT_MATCH_BINS = 1  # a peak within a bin of a mode's last frequency is the same mode
PREDICT_AMP_MAX_M = 16.0  # the amplitude estimates' bound: the heave signal's range
PREDICT_P_MAX = 0.25  # the RLS covariance's bound: with n = 7 parameters the P update's
# product K_i (P phi)_j stays below (n p_max)^2 2^60 / lambda < 2^62 (firmware.common.blocks.rls)

_DECLARATIONS: tuple[Param, ...] = (
    # ---------------------------------------------------------------- set point
    enum("control_mode", CONTROL_MODES, "heave", SETPOINT,
         "heave: the PID tracks the vessel's heave in motor revolutions (active heave "
         "compensation); ramp_test: an actuator test routine drives a triangular linear-model "
         "voltage (ramp_amp_v, ramp_period_s) through the same corrections and dither, for "
         "`hil characterize winch`."),
    integer("sp_delay_ms", "ms", 200, 0, 1000, SETPOINT,
            "The set point is the heave this long ago [PAPER: 'acts on the prescribed signal "
            "with a delay of 0.2 seconds'; the MPC previews it]."),
    integer("heave_cycle_ms", "ms", 10, 1, 100, SETPOINT,
            "Cycle time of WINCH_HEAVE (dbc/winch.dbc): the delay line's sample spacing."),
    real("drum_diameter_m", "m", 0.446, 0.05, 5.0, SETPOINT,
         "Winch drum diameter: heave to motor revolutions, rev = m / (pi D) [PAPER: 16 in]."),
    # ---------------------------------------------------------------- PID
    real("pid_kp_v_per_rev", "V/rev", 8.0, 0.0, 100.0, PID,
         "Proportional gain Kp of eq. (2) [PAPER, Table I]."),
    real("pid_ti_s", "s", 1.0, 0.01, 1e4, PID,
         "Integral time Ti of eq. (2) [ASSUMED: Table I printed '1 3 [min]', digits lost; the "
         "paper tuned its PID on a step response. Ti = 1 s is the smallest of 0.25, 0.5, 1, 2, "
         "4 s whose 0.5 m heave step on the emulated winch overshoots under 20 % (17.5 %; Ti "
         "0.5 s: 25.6 %, 2 s: 13.2 %, Td 4 ms). pid_i_enable=0 switches it off."),
    flag("pid_i_enable", True, PID, "Integral term of eq. (2) on/off."),
    real("pid_td_s", "s", 0.004, 0.0, 1.0, PID,
         "Derivative time Td of eq. (2), on the process variable [ASSUMED: Table I printed "
         "'1 4 [min]', digits lost; a small Td adds phase at the crossover without amplifying "
         "the encoder's one-count steps into more than Kp Td / T / 4096 = 8 mV per count]."),
    real("u_max_v", "V", 3.0, 0.1, 8.0, PID,
         "Bound on the PID's linear-model voltage u and on its integral (anti-windup): "
         "beyond +-2.5 V the valve is at full stroke."),
    # ---------------------------------------------------------------- valve
    flag("deadband_enable", True, VALVE,
         "Dead-band correction: add the offset that skips the valve's dead band [PAPER] (with "
         "linearize_enable)."),
    real("deadband_lo_v", "V", 4.37, 0.0, 10.0, VALVE,
         "Lower edge of the valve's dead band: below it the valve opens to reel out [PAPER]."),
    real("deadband_hi_v", "V", 7.12, 0.0, 10.0, VALVE,
         "Upper edge of the valve's dead band: above it the valve opens to reel in [PAPER]."),
    real("deadband_blend_v", "V", 0.02, 0.001, 0.5, VALVE,
         "Half width of the blend around zero demand in which the correction moves linearly "
         "from the neutral to the band's edges: no jump at zero [ASSUMED: 20 mV, a few ADC "
         "counts of a valve driver]."),
    real("valve_min_v", "V", 0.0, 0.0, 16.0, VALVE, "Lowest valve control voltage (output limit)."),
    real("valve_max_v", "V", 10.0, 0.0, 16.0, VALVE,
         "Highest valve control voltage (output limit; PVE supply 10 V [ASSUMED])."),
    # ---------------------------------------------------------------- linearization
    flag("linearize_enable", True, LINEARIZE,
         "The paper's signal modifiers, both: dead-band correction (deadband_enable) and "
         "nonlinear-gain correction (gain_correction_enable); 0 drives the valve with the "
         "PID's linear-model voltage around the neutral, as if it were a servo valve."),
    flag("gain_correction_enable", True, LINEARIZE,
         "Nonlinear-gain correction: invert the measured speed/voltage curve [PAPER Fig. 2] "
         "(with linearize_enable)."),
    real("gain_lin_rps_per_v", "rps/V", 1.8, 0.1, 50.0, LINEARIZE,
         "Measured gain inside the linear range, = the linear model the PID assumes [PAPER: "
         "-2 V meant -3.6 rps]."),
    real("gain_knee_v", "V", 1.68, 0.05, 4.0, LINEARIZE,
         "Corrected voltage where the measured gain leaves the linear model [PAPER]."),
    real("gain_hi_rps_per_v", "rps/V", 5.55, 0.1, 100.0, LINEARIZE,
         "Measured gain beyond the knee [PAPER: -2 V gave -4.8 rps: (4.8 - 3.024) / 0.32]."),
    # ---------------------------------------------------------------- dither
    flag("dither_enable", True, DITHER, "Sinusoidal dither on the valve voltage [PAPER]."),
    real("dither_amp_v", "V", 0.3, 0.0, 2.0, DITHER, "Dither amplitude, peak [PAPER: 0.3 V]."),
    real("dither_hz", "Hz", 100.0, 1.0, 250.0, DITHER,
         "Dither frequency [ASSUMED: the paper's digits were lost; generic proportional-"
         "solenoid drivers dither at 60-400 Hz (REFERENCE 3); 100 Hz is 10 samples a period "
         "of the 1 kHz task, which synthesizes at most 250 Hz]."),
    # ---------------------------------------------------------------- actuator test
    real("ramp_amp_v", "V", 2.5, 0.0, 8.0, TEST,
         "ramp_test: amplitude of the triangular linear-model voltage."),
    real("ramp_period_s", "s", 40.0, 0.1, 3600.0, TEST,
         "ramp_test: period of the triangle (0 -> +A -> -A -> 0); quasi-static when the "
         "quarter period is many speed time constants (1/24 s)."),
    # ---------------------------------------------------------------- prediction model
    real("model_gain_rps_per_v", "rps/V", 1.8, 0.1, 20.0, MODEL,
         "Prediction model of the linearized winch, the MPC's (winch_controller=mpc): motor "
         "speed per volt of linear-model (corrected) voltage in steady state [PAPER: 1.8 "
         "rps/V; MEASURED by hil identify winch]."),
    real("model_tau_s", "s", 1.0 / 24.0, 0.002, 1.0, MODEL,
         "Its time constant: the speed follows the voltage as a first-order lag "
         "[PAPER: a corner near 24 rad/s, 1/24 s; MEASURED by hil identify winch]."),
    enum("winch_controller", CONTROLLERS, "pid", MODEL,
         "pid: the paper's PID (eq. 2); mpc: the model predictive controller, a fixed number of "
         "fast-gradient iterations in fixed point every 10 ms on the model above, its reference "
         "preview the set-point delay's, and beyond it the heave prediction's."),
    integer("mpc_np_steps", "steps", 50, 2, 100, MODEL,
            "MPC prediction horizon Np in 10 ms steps [ASSUMED: the paper's digits were lost; "
            "0.5 s, a few speed time constants and the 0.2 s preview]."),
    integer("mpc_nc_steps", "steps", 10, 1, 50, MODEL,
            "MPC control horizon Nc in 10 ms steps (the move held after it) [ASSUMED]."),
    real("mpc_q_per_rev2", "1/rev^2", 1.0, 0.0, 1e6, MODEL,
         "MPC weight on the position error squared (the paper's Q)."),
    real("mpc_rho_per_v2", "1/V^2", 0.001, 0.0, 1e6, MODEL,
         "MPC weight on the voltage squared (the paper's P) [MEASURED: of 0.01, 0.003 and "
         "0.001, 0.001 tracks best with a preview beyond the delay (0.48 cm against 0.85 with "
         "0.01 on the 80 s test case); the condensed Hessian's condition number is then about "
         "1,000 (377 with 0.01), which 20 fast-gradient iterations still solve to a few % of "
         "the optimal cost (metrics.json mpc_cost_gap_rel_*)]."),
    real("mpc_lam_per_v2", "1/V^2", 0.01, 0.0, 1e6, MODEL,
         "MPC weight on the voltage's step-to-step change squared (the paper's R) [ASSUMED]."),
    integer("mpc_iters", "-", 20, 1, 200, MODEL,
            "Fast-gradient iterations per solve (fixed: the 10 ms task's cost is known)."),
    real("mpc_du_max_v", "V", 1.0, 0.01, 10.0, MODEL,
         "Largest change of the MPC's voltage from one 10 ms step to the next (the rate "
         "bound)."),
    # ---------------------------------------------------------------- heave prediction
    flag("predict_enable", 1, PREDICT,
         "winch_controller=mpc: predict the heave beyond the newest sample (FFT modes, a "
         "Kalman filter of their amplitudes and phases; firmware/winch/predict.py) and report "
         "it in WINCH_PREDICT."),
    enum("mpc_preview", PREVIEWS, "predict", PREDICT,
         "The MPC's reference beyond the set-point delay (the heave after the newest sample): "
         "hold: the newest sample held; linear: it continued with its slope over the last "
         "100 ms; predict: the same, bent by the predicted modes' curvature (linear until the "
         "first transform) [MEASURED, 80 s, README 'The heave prediction'; predict needs "
         "predict_enable]."),
    integer("predict_modes", "-", 3, 1, 3, PREDICT,
            "Wave modes tracked (the spectrum's strongest peaks) [the test case's three]."),
    integer("predict_fft_points", "-", 64, 16, 256, PREDICT,
            "Samples in the spectral window, a power of two (one FFT stage runs per 100 ms)."),
    integer("predict_fft_spacing_ms", "ms", 800, 100, 2000, PREDICT,
            "Spacing of the window's samples, a multiple of 100 ms (each the mean of the 100 ms "
            "samples between) [ASSUMED: 64 x 0.8 s = 51.2 s resolves modes 0.02 Hz apart; "
            "Nyquist 0.625 Hz is above sea waves]."),
    real("predict_min_window_s", "s", 12.8, 0.2, 600.0, PREDICT,
         "History needed before the first transform (the rest of the window is zeros until "
         "it fills) [ASSUMED: a quarter window, a few wave periods]."),
    real("predict_walk", "-", 1e-3, 0.0, 1.0, PREDICT,
         "How fast the amplitudes and phases may drift: the variance of their random walk "
         "per 100 ms relative to the heave samples' noise (the Kalman form of the estimator; "
         "a mode whose frequency the FFT got slightly wrong turns slowly) [ASSUMED: tuned on "
         "the test case and the benchmark-like record]."),
    integer("predict_buffer_ms", "ms", 500, TABLE_STEP_MS, 2000, PREDICT,
            "How far beyond the newest heave sample the prediction reaches (the table, every "
            f"{TABLE_STEP_MS} ms); it must cover the MPC horizon beyond the set-point delay, "
            "plus the 100 ms between predictions and one heave cycle."),
    # ---------------------------------------------------------------- supervision
    integer("encoder_cpr", "count/rev", 4096, 16, 1 << 20, SUPERVISION,
            "Encoder counts per motor revolution (the plant's encoder_cpr)."),
    real("encoder_max_rps", "rps", 20.0, 1.0, 200.0, SUPERVISION,
         "Encoder plausibility: a change between two samples faster than this is a jump "
         "(ENCODER_PLAUSIBILITY, LIMP); twice the valve's top speed."),
    real("track_limit_rev", "rev", 0.3, 0.01, 100.0, SUPERVISION,
         "Control deviation monitor: |SP - PV| above this (0.3 rev = 42 cm of line) for "
         "track_limit_ms sets TRACKING_DEVIATION and LIMP (a stuck spool, a lost drive)."),
    integer("track_limit_ms", "ms", 300, 1, 60000, SUPERVISION,
            "How long the deviation must last."),
    real("overload_n", "N", 20000.0, 100.0, 65535.0, SUPERVISION,
         "Line tension above this sets LINE_OVERLOAD and LIMP (valve neutral: the winch "
         "stops) [ASSUMED: about twice the paper's heaviest load, 8900 N]."),
    integer("rx_timeout_periods", "-", 10, 2, 100, SUPERVISION,
            "A received message times out after this many of its cycle times without an "
            "accepted frame (as the throttle's)."),
    integer("init_valid_ms", "ms", 20, 1, 1000, SUPERVISION,
            "Time of valid inputs needed to leave INIT for RUN."),
    *SECOC_PARAMS,
)

PARAMS = ParamSet(
    _DECLARATIONS,
    rules=(
        less_than("deadband_lo_v", "deadband_hi_v"),
        less_than("valve_min_v", "deadband_lo_v"),
        less_than("deadband_hi_v", "valve_max_v"),
    ),
)


def resolve(overrides: Mapping[str, object] | None = None) -> dict[str, float | int]:
    return PARAMS.resolve(overrides)


@dataclass(frozen=True)
class RampTestParams:
    """The actuator test's triangle: phase increment per tick (U32 turn) and amplitude."""

    inc_u32: U32
    amp_q16: I32


@dataclass(frozen=True)
class WinchCal:
    """The integer calibration the winch ECU's tick reads (widths checked when built)."""

    control_mode: I32
    delay: DelayParams
    pid: WinchPidParams
    gain: GainCorrParams
    deadband: DeadBandParams
    dither: DitherParams
    encoder: EncoderParams
    ramp: RampTestParams
    valve_min_q16: I32
    valve_max_q16: I32
    neutral_q16: I32
    track_limit_q16: I32
    track_limit_ticks: I32
    overload_n: I32
    rx_timeout_periods: I32
    init_valid_ticks: I32
    secoc: SecOcCal
    controller: I32
    mpc: FgmParams
    mpc_np: I32
    mpc_du_max_q20: I32
    mpc_e_max_q16: I32  # the reference errors the solver's words are proven for
    mpc_w_max_q16: I32  # the speeds (rps) likewise
    predict: PredictParams
    mpc_preview: I32  # PREVIEW_*
    predict_mid_ms: I32  # the two predictions WINCH_PREDICT reports, ms after the frame's
    predict_end_ms: I32  # tick: 200 (the paper's Fig. 4) and the MPC horizon's end


def measured_speed_rps(u_v: float, v: Mapping[str, float | int]) -> float:
    """The measured speed/voltage curve the calibration holds (after the dead band): linear to
    the knee, ``gain_hi`` beyond (paper Fig. 2)."""
    k, knee, k_hi = v["gain_lin_rps_per_v"], v["gain_knee_v"], v["gain_hi_rps_per_v"]
    a = abs(u_v)
    w = k * a if a <= knee else k * knee + k_hi * (a - knee)
    return math.copysign(w, u_v)


def inverse_gain_v(u_v: float, v: Mapping[str, float | int]) -> float:
    """The corrected voltage u' whose measured speed is the linear model's ``K u``."""
    k, knee, k_hi = v["gain_lin_rps_per_v"], v["gain_knee_v"], v["gain_hi_rps_per_v"]
    w = k * abs(u_v)
    a = w / k if w <= k * knee else knee + (w - k * knee) / k_hi
    return math.copysign(a, u_v)


def _gain_table(v: Mapping[str, float | int]) -> GainCorrParams:
    n = round(2 * GAIN_AXIS_V * 4096 / (1 << GAIN_DX_LOG2)) + 1
    x0 = -q(GAIN_AXIS_V, 12)
    table = tuple(q(inverse_gain_v((x0 + (i << GAIN_DX_LOG2)) / 4096, v), 12) for i in range(n))
    enable = int(v["linearize_enable"] and v["gain_correction_enable"])
    return GainCorrParams(enable, x0, GAIN_DX_LOG2, table)


def _deadband(v: Mapping[str, float | int]) -> DeadBandParams:
    lo, hi, blend = v["deadband_lo_v"], v["deadband_hi_v"], v["deadband_blend_v"]
    half = (hi - lo) / 2
    enable = int(v["linearize_enable"] and v["deadband_enable"])
    return DeadBandParams(enable, q(lo, 16), q(hi, 16), q((lo + hi) / 2, 16),
                          q(blend, 16), q((half + blend) / blend, 8))


# sin(pi/2) = 1.0 is one past Q15's top
SINE_Q15 = tuple(min(q(math.sin(2 * math.pi * i / SINE_TABLE_LEN), 15), (1 << 15) - 1)
                 for i in range(SINE_TABLE_LEN))


def _dither(v: Mapping[str, float | int]) -> DitherParams:
    return DitherParams(int(v["dither_enable"]), q(v["dither_hz"] / TICK_HZ * 2 ** 32, 0),
                        q(v["dither_amp_v"], 16), SINE_Q15)


def _fft(log2n: int) -> FftParams:
    n = 1 << log2n
    w = [2 * math.pi * k / n for k in range(n // 2)]
    bitrev = tuple(int(format(k, f"0{log2n}b")[::-1], 2) for k in range(n))
    return FftParams(log2n, tuple(q(math.cos(a), 14) for a in w),
                     tuple(q(math.sin(a), 14) for a in w), bitrev)


def _predict(v: Mapping[str, float | int], mpc_reach_ms: int) -> PredictParams:
    """The heave predictor's records; ``mpc_reach_ms``: how far beyond the newest heave sample
    the MPC's preview reaches (its horizon minus the set-point delay)."""
    n = int(v["predict_fft_points"])
    spacing = int(v["predict_fft_spacing_ms"])
    if n & (n - 1):
        raise CalibrationError(f"predict_fft_points = {n}: the FFT needs a power of two "
                               "(16, 32, 64, 128 or 256)")
    if spacing % TASK_MS:
        raise CalibrationError(f"predict_fft_spacing_ms = {spacing}: a multiple of {TASK_MS} "
                               "ms (the window is sampled by the 100 ms task)")
    min_fill = math.ceil(v["predict_min_window_s"] * 1000 / spacing)
    if min_fill > n:
        raise CalibrationError(
            f"predict_min_window_s = {v['predict_min_window_s']:g} s is longer than the "
            f"window ({n} x {spacing} ms = {n * spacing / 1000:g} s)")
    buffer = int(v["predict_buffer_ms"])
    need = mpc_reach_ms + TASK_MS + int(v["heave_cycle_ms"])
    if v["winch_controller"] == CONTROLLER_MPC and v["predict_enable"] and need > buffer:
        raise CalibrationError(
            f"the MPC horizon (mpc_np_steps x {MPC_STEP_MS} ms) reaches {mpc_reach_ms} ms "
            f"beyond the set-point delay, {need} ms with the prediction's age; the prediction "
            f"buffer (predict_buffer_ms) holds {buffer} ms: raise it or shorten the horizon")
    amp = q(PREDICT_AMP_MAX_M, 24)
    n_theta = 1 + 2 * int(v["predict_modes"])
    return PredictParams(
        enable=int(v["predict_enable"] and v["winch_controller"] == CONTROLLER_MPC),
        modes=int(v["predict_modes"]),
        decim=spacing // TASK_MS,
        min_fill=max(4, min_fill),
        fft=_fft(n.bit_length() - 1),
        peak_floor_log2=PREDICT_PEAK_FLOOR_LOG2,
        k_min=max(1, math.ceil(PREDICT_MIN_HZ * n * spacing / 1000)),
        match_q8=PREDICT_MATCH_BINS << 8,
        bin_den=n * spacing,
        # a Kalman filter of a random walk (lambda = 1, the walk on P's diagonal); P relative
        # to the measurement noise, dimensionless (theta and y both m): P_MAX at the start, so
        # the first samples move the estimates fast
        rls=RlsParams(n=n_theta, lambda_q30=q(1.0, 30), inv_lambda_q30=q(1.0, 30),
                      p0_q30=q(PREDICT_P_MAX, 30), p_min_q30=q(1e-5, 30),
                      p_max_q30=q(PREDICT_P_MAX, 30),
                      trace_max_q30=q(n_theta * PREDICT_P_MAX, 30),
                      theta_lo_q24=(-amp,) * n_theta, theta_hi_q24=(amp,) * n_theta,
                      walk_q30=q(v["predict_walk"], 30)),
        table_len=(buffer + TABLE_BACK_MS) // TABLE_STEP_MS + 1,
        sine_q15=SINE_Q15,
    )


def check_mpc_bounds(v: Mapping[str, float | int]) -> None:
    """The MPC plans its moves inside ``+-u_max_v``; refuse bounds the chain after it cannot
    deliver (the plan would be clipped without the MPC knowing): beyond the gain correction's
    table, or beyond the valve's output limits once the gain and dead-band corrections are
    applied (the dither apart: it touching a limit is no planned move)."""
    u = float(v["u_max_v"])
    gain = bool(v["linearize_enable"] and v["gain_correction_enable"])
    if gain and u > GAIN_AXIS_V:
        raise CalibrationError(
            f"u_max_v = {u:g} V: the MPC's voltage bound is beyond the gain correction's table "
            f"(+-{GAIN_AXIS_V:g} V), which would clip its moves; lower u_max_v")
    corrected = inverse_gain_v(u, v) if gain else u
    if v["linearize_enable"] and v["deadband_enable"]:
        lo, hi = v["deadband_lo_v"] - corrected, v["deadband_hi_v"] + corrected
    else:
        mid = (v["deadband_lo_v"] + v["deadband_hi_v"]) / 2
        lo, hi = mid - corrected, mid + corrected
    if lo < v["valve_min_v"] or hi > v["valve_max_v"]:
        raise CalibrationError(
            f"u_max_v = {u:g} V: the MPC's voltage bound needs {lo:.2f} .. {hi:.2f} V at the "
            f"valve, beyond valve_min_v .. valve_max_v = {v['valve_min_v']:g} .. "
            f"{v['valve_max_v']:g} V, which would clip its moves; lower u_max_v")


def mpc_spec(v: Mapping[str, float | int]) -> MpcSpec:
    """The MPC's design input from resolved calibration values (the firmware's QP)."""
    return MpcSpec(
        gain_rps_per_v=v["model_gain_rps_per_v"], tau_s=v["model_tau_s"],
        step_s=MPC_STEP_MS * 1e-3, np_steps=int(v["mpc_np_steps"]),
        nc_steps=int(v["mpc_nc_steps"]), q_per_rev2=v["mpc_q_per_rev2"],
        rho_per_v2=v["mpc_rho_per_v2"], lam_per_v2=v["mpc_lam_per_v2"],
        u_max_v=v["u_max_v"], iters=int(v["mpc_iters"]))


def build_calibration(overrides: Mapping[str, object] | None = None) -> WinchCal:
    v = resolve(overrides)
    kp = v["pid_kp_v_per_rev"]
    ki_half = kp * TICK_S / v["pid_ti_s"] / 2 if v["pid_i_enable"] else 0.0
    cycle = int(v["heave_cycle_ms"])
    delay = int(v["sp_delay_ms"])
    cpr = int(v["encoder_cpr"])
    # the MPC's parameter range: speeds up to the encoder's plausibility limit, voltages up to
    # the output bound, reference errors up to MPC_E_MAX_REV (the app saturates to these)
    mpc_range = ThetaRange(w_rps=v["encoder_max_rps"], u_v=v["u_max_v"], e_rev=MPC_E_MAX_REV)
    if v["winch_controller"] == CONTROLLER_MPC:
        check_mpc_bounds(v)
    try:
        qp = design(mpc_spec(v), mpc_range)
    except MpcDesignError as exc:
        raise CalibrationError(f"the MPC cannot be built from this calibration: {exc}") \
            from None
    np_ms = int(v["mpc_np_steps"]) * MPC_STEP_MS
    predict = _predict(v, max(0, np_ms - delay))
    cal = WinchCal(
        control_mode=int(v["control_mode"]),
        delay=DelayParams(delay, cycle, q(1.0 / (math.pi * v["drum_diameter_m"]), 16),
                          max(delay, SLOPE_MS) // cycle + 2),  # (the prediction's slope)
        pid=WinchPidParams(q(kp, 16), q(ki_half, 32), q(kp * v["pid_td_s"] / TICK_S, 16),
                           q(v["u_max_v"], 16)),
        gain=_gain_table(v),
        deadband=_deadband(v),
        dither=_dither(v),
        encoder=EncoderParams(q(2 ** 32 / cpr, 0),
                              math.ceil(v["encoder_max_rps"] * cpr * TICK_S)),
        ramp=RampTestParams(q(TICK_S / v["ramp_period_s"] * 2 ** 32, 0), q(v["ramp_amp_v"], 16)),
        valve_min_q16=q(v["valve_min_v"], 16),
        valve_max_q16=q(v["valve_max_v"], 16),
        neutral_q16=q((v["deadband_lo_v"] + v["deadband_hi_v"]) / 2, 16),
        track_limit_q16=q(v["track_limit_rev"], 16),
        track_limit_ticks=int(v["track_limit_ms"]),
        overload_n=q(v["overload_n"], 0),
        rx_timeout_periods=int(v["rx_timeout_periods"]),
        init_valid_ticks=int(v["init_valid_ms"]),
        secoc=secoc_cal(v),
        controller=int(v["winch_controller"]),
        mpc=qp.fgm,
        mpc_np=int(v["mpc_np_steps"]),
        mpc_du_max_q20=q(v["mpc_du_max_v"], Z_FRAC),
        mpc_e_max_q16=q(mpc_range.e_rev, 16),
        mpc_w_max_q16=q(mpc_range.w_rps, 16),
        predict=predict,
        mpc_preview=(PREVIEW_LINEAR if v["mpc_preview"] == PREVIEW_PREDICT and not predict.enable
                     else int(v["mpc_preview"])),
        predict_mid_ms=min(200, max(0, np_ms - delay)),
        predict_end_ms=max(0, np_ms - delay),
    )
    try:
        check_record(cal, "WinchCal")
    except RecordError as exc:
        raise CalibrationError(f"the calibration does not fit the firmware's widths: {exc}") \
            from None
    return cal
