"""Pure control blocks shared by the ECU targets.

Each block is a frozen parameter record (integers, built once from the calibration), a mutable
state record and a ``*_step`` function. Blocks never import CAN, sockets, clocks or the plant, and
use integers only (see ``firmware.common.fixedpoint`` for formats and the rounding rule). The tick
period is the constant ``TICK_HZ``: the loop rate is not a parameter (rusEFI's reasoning: it is a
safety-relevant constant that every gain was designed for).
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware.common.blocks.filters import lowpass_init, lowpass_out, lowpass_step
from firmware.common.fixedpoint import div_round, isqrt, rshift_round, sat, sat32, sign

TICK_HZ = 1000  # 1 ms base task; every per-tick gain below assumes it


# --------------------------------------------------------------------------- velocity estimate
@dataclass(frozen=True, slots=True)
class VelocityParams:
    alpha_q15: int  # first-order filter on position differences, T/(tau+T) in Q15


@dataclass(slots=True)
class VelocityState:
    prev_pos_q8: int = 0
    filt: int = 0
    primed: bool = False


def velocity_step(p: VelocityParams, s: VelocityState, pos_q8: int) -> int:
    """Filtered velocity in %/s Q8 from successive positions (difference * TICK_HZ)."""
    if not s.primed:
        s.prev_pos_q8 = pos_q8
        s.filt = lowpass_init(0)
        s.primed = True
    raw_q8 = (pos_q8 - s.prev_pos_q8) * TICK_HZ
    s.prev_pos_q8 = pos_q8
    s.filt = lowpass_step(s.filt, raw_q8, p.alpha_q15)
    return lowpass_out(s.filt)


# --------------------------------------------------------------------------- reference shaper
@dataclass(frozen=True, slots=True)
class ShaperParams:
    """Square-root reference shaper (the PX4/ArduPilot ``sqrt_controller`` idea, per tick).

    Units are per tick in Q22 percent: ``vmax_q22`` in %/tick, ``acc_q22``/``dec_q22`` in
    %/tick^2. ``enabled == 0`` passes the setpoint through (reference = setpoint, no motion FF).
    """

    enabled: int
    vmax_q22: int
    acc_q22: int
    dec_q22: int


@dataclass(slots=True)
class ShaperState:
    r_q22: int = 0
    v_q22: int = 0


SHAPER_Q = 22
_Q8_TO_Q22 = SHAPER_Q - 8


def shaper_reset(s: ShaperState, pos_q8: int) -> None:
    """Start the reference at the measured position, at rest (bumpless engagement)."""
    s.r_q22 = pos_q8 << _Q8_TO_Q22
    s.v_q22 = 0


def shaper_step(p: ShaperParams, s: ShaperState, sp_q8: int) -> tuple[int, int, int]:
    """Move the reference towards ``sp_q8`` within the velocity/acceleration limits.

    The velocity target is ``sign(d) * min(vmax, u)`` with ``u`` the fastest speed from which
    the distance left after this tick's move can still be braked at ``dec``. The velocity
    moves to the target by at most ``acc`` (speeding up) or ``dec`` (braking) per tick.
    Arrival within one step snaps to the setpoint, so the reference ends exactly on it.

    Returns ``(r_pct_q8, v_pctps_q8, a_pctps2)``: reference position (% Q8), velocity (%/s Q8)
    and acceleration (%/s^2, Q0).
    """
    target = sp_q8 << _Q8_TO_Q22
    if not p.enabled:
        s.r_q22 = target
        s.v_q22 = 0
        return sp_q8, 0, 0
    d = target - s.r_q22
    v = s.v_q22
    dist = d if d >= 0 else -d
    speed = v if v >= 0 else -v
    # Fastest new speed u from which the distance left *after* this tick's move,
    # |d| - (|v| + u) / 2, can still be braked at dec (u^2 / (2 dec)):
    # u^2 + dec u - dec (2|d| - |v|) <= 0. Taking the distance before the move instead starts
    # braking a tick late and arrives at speed, then stops in one tick far beyond dec.
    dec = p.dec_q22
    room = 2 * dist - speed
    v_allow = (isqrt(dec * dec + 4 * dec * room) - dec) >> 1 if room > 0 else 0
    v_tgt = sign(d) * (p.vmax_q22 if v_allow > p.vmax_q22 else v_allow)
    dv = v_tgt - v
    braking = (v > 0 and dv < 0) or (v < 0 and dv > 0)
    lim = p.dec_q22 if braking else p.acc_q22
    v_new = v + sat(dv, -lim, lim)
    step = (v + v_new) >> 1
    if (d >= 0 and step >= d) or (d <= 0 and step <= d):
        # Arrives within this tick: land on the setpoint and stop.
        v_new = 0
        s.r_q22 = target
    else:
        s.r_q22 += step
    a_q22 = v_new - v
    s.v_q22 = v_new
    r_q8 = rshift_round(s.r_q22, _Q8_TO_Q22)
    v_q8 = rshift_round(v_new * TICK_HZ, _Q8_TO_Q22)
    a_q0 = rshift_round(a_q22 * TICK_HZ * TICK_HZ, SHAPER_Q)
    return r_q8, v_q8, a_q0


# --------------------------------------------------------------------------- position PID
@dataclass(frozen=True, slots=True)
class PidParams:
    """Parallel PID, output current in A Q10.

    ``kp_q16``: A/% in Q16; ``ki_t_q32``: Ki*T in A/% Q32 (integrator kept in A Q26);
    ``kd_q20``: A/(%/s) in Q20 on the (filtered) velocity error; ``i_enable`` 0 freezes and
    clears the integrator (a P+D loop, used to show the friction boundary).
    """

    kp_q16: int
    ki_t_q32: int
    kd_q20: int
    i_enable: int
    out_min_q10: int
    out_max_q10: int


@dataclass(slots=True)
class PidState:
    int_q26: int = 0


def pid_step(
    p: PidParams, s: PidState, e_q8: int, v_ref_q8: int, v_meas_q8: int, sat_dir: int
) -> int:
    """One PID step; returns the current demand in A Q10 (saturated to the output limits).

    Derivative on measurement: the D term acts on ``v_ref - v_meas`` where ``v_ref`` is the
    shaped reference's planned velocity, never on the raw setpoint, so a setpoint step gives no
    derivative kick. Anti-windup: conditional integration. The integrator does not move further
    in the direction ``sat_dir`` (+1/-1) in which the output chain saturated on the previous
    tick (TI DCL's clamping PI), and it is clamped to the output limits. It also holds while
    the reference moves (``v_ref != 0``): the lag of a planned move is not a steady disturbance,
    and integrating it was the main cause of overshoot (4.5 % -> 0.1 % on the 10 -> 80 % step,
    with the plate creeping on the wound-up integrator once friction was compensated).
    """
    if p.i_enable and v_ref_q8 == 0:
        inc = rshift_round(p.ki_t_q32 * e_q8, 14)
        if not ((sat_dir > 0 and inc > 0) or (sat_dir < 0 and inc < 0)):
            lo = p.out_min_q10 << 16
            hi = p.out_max_q10 << 16
            s.int_q26 = sat(s.int_q26 + inc, lo, hi)
    elif not p.i_enable:
        s.int_q26 = 0
    up = rshift_round(p.kp_q16 * e_q8, 14)
    ui = rshift_round(s.int_q26, 16)
    ud = rshift_round(p.kd_q20 * (v_ref_q8 - v_meas_q8), 18)
    return sat(up + ui + ud, p.out_min_q10, p.out_max_q10)


# --------------------------------------------------------------------------- current PI
@dataclass(frozen=True, slots=True)
class CurrentPiParams:
    """Motor-current PI whose zero cancels the armature pole ``a = exp(-T R / L)``.

    ``C(z) = Kp (z - a) / (z - 1)`` split as ``P = Kp a``, ``I += Kp (1 - a)`` per tick
    (MotorWare's current PI idea). Gains in V/A Q12; ``kemf_q20`` is the back-EMF constant in
    V/(%/s) Q20 fed forward from the planned velocity; ``duty_max_q15`` the H-bridge limit.
    """

    kp_q12: int
    ki_q12: int
    kemf_q20: int
    duty_max_q15: int


@dataclass(slots=True)
class CurrentPiState:
    v_int_q16: int = 0


def current_pi_reset(s: CurrentPiState) -> None:
    s.v_int_q16 = 0


def current_pi_step(
    p: CurrentPiParams,
    s: CurrentPiState,
    i_ref_q10: int,
    i_meas_q10: int,
    v_ref_q8: int,
    vbat_v_q8: int,
) -> tuple[int, int]:
    """One current-loop step; returns ``(duty_q15, sat_dir)``.

    Battery compensation: the voltage demand is divided by the measured battery voltage, so the
    loop gain does not change with Vbatt (rusEFI scales ``duty *= 14/Vbatt`` for the same
    reason). ``sat_dir`` is +1/-1 when the duty hit its limit, for the anti-windup upstream.
    """
    e = i_ref_q10 - i_meas_q10
    inc = rshift_round(p.ki_q12 * e, 6)
    up_q8 = rshift_round(p.kp_q12 * e, 14)
    emf_q8 = rshift_round(p.kemf_q20 * v_ref_q8, 20)
    v_q8 = up_q8 + rshift_round(s.v_int_q16 + inc, 8) + emf_q8
    duty = duty_from_voltage(v_q8, vbat_v_q8)
    lim = p.duty_max_q15
    if duty > lim:
        duty, sat_dir = lim, 1
    elif duty < -lim:
        duty, sat_dir = -lim, -1
    else:
        sat_dir = 0
    # Conditional integration: integrate unless it pushes further into the saturation.
    if not ((sat_dir > 0 and inc > 0) or (sat_dir < 0 and inc < 0)):
        s.v_int_q16 = sat32(s.v_int_q16 + inc)
    return duty, sat_dir


def duty_from_voltage(v_q8: int, vbat_v_q8: int) -> int:
    """Duty (Q15) giving average bridge voltage ``v`` at battery voltage ``vbat`` (both V Q8).

    A battery reading below 1 V is treated as 1 V so a bad reading cannot blow the duty up; the
    duty limit downstream bounds the result anyway.
    """
    vb = vbat_v_q8 if vbat_v_q8 > 256 else 256
    return div_round(v_q8 << 15, vb)


# --------------------------------------------------------------------------- feed-forwards
@dataclass(frozen=True, slots=True)
class SpringFfParams:
    """Return-spring and preload model around limp-home, in current units.

    ``i = k * (r - lh) + preload * ramp((r - lh) / band)``; the ramp is linear over
    ``+-2**band_log2`` (position Q8 units) instead of a sign() step, so the feed-forward is
    continuous where the two springs meet at limp-home.
    """

    k_q16: int  # A/% Q16
    preload_q10: int  # A Q10
    lh_q8: int  # limp-home position, % Q8
    band_log2: int


def spring_ff(p: SpringFfParams, r_q8: int) -> int:
    d = r_q8 - p.lh_q8
    lin = rshift_round(p.k_q16 * d, 14)
    ramp = sat(rshift_round(p.preload_q10 * d, p.band_log2), -p.preload_q10, p.preload_q10)
    return lin + ramp


@dataclass(frozen=True, slots=True)
class InertiaFfParams:
    """Dynamic feed-forward ``i = J a + B v`` of the identified linear part ``G_th``."""

    j_q24: int  # A/(%/s^2) Q24
    b_q24: int  # A/(%/s) Q24


def inertia_ff(p: InertiaFfParams, v_q8: int, a_q0: int) -> int:
    return rshift_round(p.j_q24 * a_q0, 14) + rshift_round(p.b_q24 * v_q8, 22)


# --------------------------------------------------------------------------- friction
FRICTION_OFF = 0
FRICTION_COULOMB = 1
FRICTION_STRIBECK = 2


@dataclass(frozen=True, slots=True)
class FrictionParams:
    """Friction compensator, in current units (A Q10).

    ``mode``: FRICTION_OFF, FRICTION_COULOMB (``Fc*sign(v)``) or FRICTION_STRIBECK
    (``[Fc + (Fs-Fc) exp(-(v/vs)^2)] sign(v)``, the exponential from ``stribeck_q15``, a table
    over ``|v|`` with spacing ``2**table_dx_log2`` (%/s Q8) computed at calibration time).
    ``v_db_q8``: velocity dead band. Inside it the measured velocity is treated as zero (noise
    on sign(v) would otherwise chatter and, for the estimator, bias Fc: seed section 4.3); the
    direction then comes from the planned motion (reference velocity beyond ``v_db_q8``), else
    from the position error beyond ``e_db_q8``, else there is no compensation.
    """

    mode: int
    fc_q10: int
    fs_q10: int
    v_db_q8: int
    e_db_q8: int
    table_dx_log2: int
    stribeck_q15: tuple[int, ...]


def friction_comp(p: FrictionParams, v_meas_q8: int, v_ref_q8: int, e_q8: int) -> int:
    if p.mode == FRICTION_OFF:
        return 0
    if v_meas_q8 > p.v_db_q8 or v_meas_q8 < -p.v_db_q8:
        direction = 1 if v_meas_q8 > 0 else -1
        speed = v_meas_q8 if v_meas_q8 > 0 else -v_meas_q8
    else:
        speed = 0
        if v_ref_q8 > p.v_db_q8 or v_ref_q8 < -p.v_db_q8:
            direction = 1 if v_ref_q8 > 0 else -1
        elif e_q8 > p.e_db_q8 or e_q8 < -p.e_db_q8:
            direction = 1 if e_q8 > 0 else -1
        else:
            return 0
    if p.mode == FRICTION_COULOMB:
        return direction * p.fc_q10
    tab = p.stribeck_q15
    i = speed >> p.table_dx_log2
    if i >= len(tab) - 1:
        w = tab[-1]
    else:
        frac = speed - (i << p.table_dx_log2)
        w = tab[i] + rshift_round((tab[i + 1] - tab[i]) * frac, p.table_dx_log2)
    return direction * (p.fc_q10 + rshift_round((p.fs_q10 - p.fc_q10) * w, 15))


# --------------------------------------------------------------------------- dual sensor
@dataclass(frozen=True, slots=True)
class DualSensorParams:
    """Two potentiometers with opposite slopes, 12-bit ADC counts.

    ``pos = (count - c0) * gain`` with ``gain`` in (% Q8 per count) Q16 (negative for the falling
    sensor). A count outside ``[range_lo, range_hi]`` means a short or an open wire.
    Disagreement above ``plaus_q8`` for more than ``plaus_ticks`` ticks is implausible.
    """

    c0_1: int
    gain1_q16: int
    c0_2: int
    gain2_q16: int
    range_lo: int
    range_hi: int
    plaus_q8: int
    plaus_ticks: int


@dataclass(slots=True)
class DualSensorState:
    disagree_ticks: int = 0


DS_OK = 0
DS_RANGE1 = 1
DS_RANGE2 = 2
DS_IMPLAUSIBLE = 4


def dual_sensor_step(
    p: DualSensorParams, s: DualSensorState, c1: int, c2: int
) -> tuple[int, int, int, int]:
    """Returns ``(pos_q8, pos1_q8, pos2_q8, flags)``; ``pos`` is the mean of both sensors."""
    pos1 = rshift_round((c1 - p.c0_1) * p.gain1_q16, 16)
    pos2 = rshift_round((c2 - p.c0_2) * p.gain2_q16, 16)
    flags = DS_OK
    if c1 < p.range_lo or c1 > p.range_hi:
        flags |= DS_RANGE1
    if c2 < p.range_lo or c2 > p.range_hi:
        flags |= DS_RANGE2
    diff = pos1 - pos2
    if diff > p.plaus_q8 or diff < -p.plaus_q8:
        s.disagree_ticks += 1
        if s.disagree_ticks > p.plaus_ticks:
            flags |= DS_IMPLAUSIBLE
    else:
        s.disagree_ticks = 0
    return rshift_round(pos1 + pos2, 1), pos1, pos2, flags
