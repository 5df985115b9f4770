"""Parallel PID with derivative on the measured velocity and conditional-integration anti-windup."""
# fxp: tick  (runs in the ECU tick: integer-only, width-checked in the test suite)

from __future__ import annotations

from dataclasses import dataclass

from firmware.common.fixedpoint import rshift_round, sat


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
