"""Parallel PID with derivative on the measured velocity and conditional-integration anti-windup."""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32
from firmware.common.fixedpoint import mul_q, rshift_round, sat, sub_sat


@dataclass(frozen=True, slots=True)
class PidParams:
    """Parallel PID, output current in A Q10.

    ``kp_q16``: A/% in Q16; ``ki_t_q32``: Ki*T in A/% Q32 (integrator kept in A Q26);
    ``kd_q20``: A/(%/s) in Q20 on the (filtered) velocity error; ``i_enable`` 0 freezes and
    clears the integrator (a P+D loop, used to show the friction boundary).
    """

    kp_q16: I32
    ki_t_q32: I32
    kd_q20: I32
    i_enable: bool
    out_min_q10: I16
    out_max_q10: I16


@dataclass(slots=True)
class PidState:
    int_q26: I32 = 0  # clamped to the output limits << 16: at most 2^15 << 16 = 2^31 - 1


def pid_step(
    p: PidParams, s: PidState, e_q8: I32, v_ref_q8: I32, v_meas_q8: I32, sat_dir: int
) -> I32:
    """One PID step; returns the current demand in A Q10 (saturated to the output limits).

    Derivative on measurement: the D term acts on ``v_ref - v_meas`` where ``v_ref`` is the
    shaped reference's planned velocity, never on the raw setpoint, so a setpoint step gives no
    derivative kick. Anti-windup: conditional integration. The integrator does not move further
    in the direction ``sat_dir`` (+1/-1) in which the output chain saturated on the previous
    tick (TI DCL's clamping PI), and it is clamped to the output limits. It also holds while
    the reference moves (``v_ref != 0``): the lag of a planned move is not a steady disturbance,
    and integrating it was the main cause of overshoot (4.5 % -> 0.1 % on the 10 -> 80 % step,
    with the plate creeping on the wound-up integrator once friction was compensated).

    Widths: every product is a 32 x 32 -> 64-bit ``mul_q`` saturated back to I32 (``ki_t_q32 *
    e_q8`` and ``kd_q20 * (v_ref - v_meas)`` on a sensor glitch need the 64 bits); the velocity
    difference saturates first; the sum of the three terms is formed in the accumulator and
    clamped to the output limits.
    """
    if p.i_enable and v_ref_q8 == 0:
        inc = mul_q(p.ki_t_q32, e_q8, 14)
        if not ((sat_dir > 0 and inc > 0) or (sat_dir < 0 and inc < 0)):
            lo = p.out_min_q10 << 16
            hi = p.out_max_q10 << 16
            s.int_q26 = sat(s.int_q26 + inc, lo, hi)
    elif not p.i_enable:
        s.int_q26 = 0
    up = mul_q(p.kp_q16, e_q8, 14)
    ui = rshift_round(s.int_q26, 16)
    ud = mul_q(p.kd_q20, sub_sat(v_ref_q8, v_meas_q8), 18)
    return sat(up + ui + ud, p.out_min_q10, p.out_max_q10)


def pid_hand_over(p: PidParams, s: PidState, d_ff_q10: I32) -> None:
    """A feed-forward term just grew by ``d_ff_q10`` (A Q10): release as much of the
    integrator, in that direction, down to zero at most.

    Bumpless hand-over of an estimated feed-forward (the adaptive preload). The integrator has
    been carrying part of what the feed-forward lacked, and it integrates only while the
    reference stands still, so on a moving reference that part would stay as a tracking offset
    for as long as the reference keeps moving. It carries at most what was lacking and only in
    that direction, so the release stops at zero: an integrator of the other sign, or one that
    had not yet charged fully, is not pushed past it (that would leave the opposite offset).
    """
    d: I32 = sat(d_ff_q10, p.out_min_q10, p.out_max_q10) << 16
    x: I32 = s.int_q26
    if d > 0 and x > 0:
        s.int_q26 = x - d if x > d else 0
    elif d < 0 and x < 0:
        s.int_q26 = x - d if x < d else 0
