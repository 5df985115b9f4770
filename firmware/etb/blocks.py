"""Throttle-body blocks: the DC-motor current loop, the return-spring feed-forward, the dual TPS.

Same form as ``firmware/common/blocks``: a frozen parameter record, a state record, a step.
Every product is a saturating 32 x 32 -> 64-bit ``mul_q``; sums of saturated terms are clamped
(``add_sat``, ``sat32``) where they are stored.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32, U16
from firmware.common.fixedpoint import add_sat, div_round, mul_q, rshift_round, sat, sat32

VBAT_FLOOR_Q8 = 256  # a battery reading below 1 V is treated as 1 V (see duty_from_voltage)


# --------------------------------------------------------------------------- current PI
@dataclass(frozen=True, slots=True)
class CurrentPiParams:
    """Motor-current PI whose zero cancels the armature pole ``a = exp(-T R / L)``.

    ``C(z) = Kp (z - a) / (z - 1)`` split as ``P = Kp a``, ``I += Kp (1 - a)`` per tick
    (MotorWare's current PI idea). Gains in V/A Q12; ``kemf_q20`` is the back-EMF constant in
    V/(%/s) Q20 fed forward from the planned velocity; ``duty_max_q15`` the H-bridge limit.
    """

    kp_q12: I32
    ki_q12: I32
    kemf_q20: I32
    duty_max_q15: I16


@dataclass(slots=True)
class CurrentPiState:
    v_int_q16: I32 = 0


def current_pi_reset(s: CurrentPiState) -> None:
    s.v_int_q16 = 0


def current_pi_step(
    p: CurrentPiParams,
    s: CurrentPiState,
    i_ref_q10: I32,
    i_meas_q10: I16,
    v_ref_q8: I32,
    vbat_v_q8: U16,
) -> tuple[I16, int]:
    """One current-loop step; returns ``(duty_q15, sat_dir)``.

    Battery compensation: the voltage demand is divided by the measured battery voltage, so the
    loop gain does not change with Vbatt (rusEFI scales ``duty *= 14/Vbatt`` for the same
    reason). ``sat_dir`` is +1/-1 when the duty hit its limit, for the anti-windup upstream.
    """
    e = sat32(i_ref_q10 - i_meas_q10)
    inc = mul_q(p.ki_q12, e, 6)
    up_q8 = mul_q(p.kp_q12, e, 14)
    emf_q8 = mul_q(p.kemf_q20, v_ref_q8, 20)
    v_q8 = sat32(up_q8 + rshift_round(s.v_int_q16 + inc, 8) + emf_q8)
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


def duty_from_voltage(v_q8: I32, vbat_v_q8: U16) -> I32:
    """Duty (Q15) giving average bridge voltage ``v`` at battery voltage ``vbat`` (both V Q8).

    A battery reading below 1 V is treated as 1 V so a bad reading cannot blow the duty up; the
    duty limit downstream bounds the result anyway. ``v << 15`` needs 47 bits (I64).
    """
    vb = vbat_v_q8 if vbat_v_q8 > VBAT_FLOOR_Q8 else VBAT_FLOOR_Q8
    return div_round(v_q8 << 15, vb)


# --------------------------------------------------------------------------- spring feed-forward
@dataclass(frozen=True, slots=True)
class SpringFfParams:
    """Return-spring and preload model around limp-home, in current units.

    ``i = k * (r - lh) + preload * ramp((r - lh) / band)``; the ramp is linear over
    ``+-2**band_log2`` (position Q8 units) instead of a sign() step, so the feed-forward is
    continuous where the two springs meet at limp-home.
    """

    k_q16: I32  # A/% Q16
    preload_q10: I16  # A Q10
    lh_q8: I16  # limp-home position, % Q8
    band_log2: int


def spring_ff(p: SpringFfParams, r_q8: I16, preload_q10: I32 | None = None) -> I32:
    """``preload_q10``: the estimated preload (adaptive compensation); ``None``: the
    calibration's."""
    pre: I32 = p.preload_q10 if preload_q10 is None else preload_q10
    d = r_q8 - p.lh_q8
    lin = mul_q(p.k_q16, d, 14)
    ramp = sat(rshift_round(pre * d, p.band_log2), -pre, pre)
    return add_sat(lin, ramp)


# --------------------------------------------------------------------------- dual TPS
@dataclass(frozen=True, slots=True)
class DualSensorParams:
    """Two potentiometers with opposite slopes, 12-bit ADC counts.

    ``pos = (count - c0) * gain`` with ``gain`` in (% Q8 per count) Q16 (negative for the falling
    sensor). A count outside ``[range_lo, range_hi]`` means a short or an open wire.
    Disagreement above ``plaus_q8`` for more than ``plaus_ticks`` ticks is implausible.
    """

    c0_1: U16
    gain1_q16: I32
    c0_2: U16
    gain2_q16: I32
    range_lo: U16
    range_hi: U16
    plaus_q8: I32
    plaus_ticks: I32


@dataclass(slots=True)
class DualSensorState:
    disagree_ticks: I32 = 0  # counts up to plaus_ticks + 1 only


DS_OK = 0
DS_RANGE1 = 1
DS_RANGE2 = 2
DS_IMPLAUSIBLE = 4


def dual_sensor_step(
    p: DualSensorParams, s: DualSensorState, c1: U16, c2: U16
) -> tuple[I16, I16, I16, int]:
    """Returns ``(pos_q8, pos1_q8, pos2_q8, flags)``; ``pos`` is the mean of both sensors.

    Each position saturates to I16 (-128 .. 128 % of travel): a count far outside the
    calibration (a short) gives the end value, and the range check flags it anyway.
    """
    pos1 = mul_q(c1 - p.c0_1, p.gain1_q16, 16, 16)
    pos2 = mul_q(c2 - p.c0_2, p.gain2_q16, 16, 16)
    flags = DS_OK
    if c1 < p.range_lo or c1 > p.range_hi:
        flags |= DS_RANGE1
    if c2 < p.range_lo or c2 > p.range_hi:
        flags |= DS_RANGE2
    diff = pos1 - pos2
    if diff > p.plaus_q8 or diff < -p.plaus_q8:
        if s.disagree_ticks <= p.plaus_ticks:
            s.disagree_ticks += 1
        if s.disagree_ticks > p.plaus_ticks:
            flags |= DS_IMPLAUSIBLE
    else:
        s.disagree_ticks = 0
    return rshift_round(pos1 + pos2, 1), pos1, pos2, flags
