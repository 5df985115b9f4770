"""Square-root reference shaper: a setpoint into a motion within speed and acceleration limits."""
# fxp: tick  (runs in the ECU tick: integer-only, width-checked in the test suite)

from __future__ import annotations

from dataclasses import dataclass

from canlayer.timebase import TICK_HZ
from firmware.common.fixedpoint import isqrt, rshift_round, sat, sign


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
