"""Square-root reference shaper: a setpoint into a motion within speed and acceleration limits."""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32, I64
from canlayer.timebase import TICK_HZ
from firmware.common.fixedpoint import isqrt, rshift_round, sat, sign


@dataclass(frozen=True, slots=True)
class ShaperParams:
    """Square-root reference shaper (the PX4/ArduPilot ``sqrt_controller`` idea, per tick).

    Units are per tick in Q22 percent: ``vmax_q22`` in %/tick, ``acc_q22``/``dec_q22`` in
    %/tick^2. ``enabled == 0`` passes the setpoint through (reference = setpoint, no motion FF).
    """

    enabled: bool
    vmax_q22: I32
    acc_q22: I32
    dec_q22: I32


@dataclass(slots=True)
class ShaperState:
    r_q22: I32 = 0  # an I16 position << 14 fits
    v_q22: I32 = 0


SHAPER_Q = 22
_Q8_TO_Q22 = SHAPER_Q - 8


def shaper_reset(s: ShaperState, pos_q8: I16) -> None:
    """Start the reference at the measured position, at rest (bumpless engagement)."""
    s.r_q22 = pos_q8 << _Q8_TO_Q22
    s.v_q22 = 0


def shaper_step(p: ShaperParams, s: ShaperState, sp_q8: I16) -> tuple[I16, I32, I32]:
    """Move the reference towards ``sp_q8`` within the velocity/acceleration limits.

    The velocity target is ``sign(d) * min(vmax, u)`` with ``u`` the fastest speed from which
    the distance left after this tick's move can still be braked at ``dec``. The velocity
    moves to the target by at most ``acc`` (speeding up) or ``dec`` (braking) per tick.
    Arrival within one step snaps to the setpoint, so the reference ends exactly on it.

    Returns ``(r_pct_q8, v_pctps_q8, a_pctps2)``: reference position (% Q8), velocity (%/s Q8)
    and acceleration (%/s^2, Q0).

    Rounding: the brakeable speed ``v_allow`` and the per-tick advance ``step`` are halved with
    a floor (``>> 1``), the named exception to the round-half-up rule: rounding either up could
    put the reference a fraction of an LSB beyond what braking at ``dec`` allows.

    Widths: positions are I16 << 14, so distances stay inside 2^31 and ``room`` (up to twice a
    distance) is kept in I64; ``dec^2 + 4 dec room`` is at most 2^44 + 2^56 (I64).
    """
    target = sp_q8 << _Q8_TO_Q22
    if not p.enabled:
        s.r_q22 = target
        s.v_q22 = 0
        return sp_q8, 0, 0
    d: I32 = target - s.r_q22
    v: I32 = s.v_q22
    dist: I32 = d if d >= 0 else -d
    speed: I32 = v if v >= 0 else -v
    # Fastest new speed u from which the distance left *after* this tick's move,
    # |d| - (|v| + u) / 2, can still be braked at dec (u^2 / (2 dec)):
    # u^2 + dec u - dec (2|d| - |v|) <= 0. Taking the distance before the move instead starts
    # braking a tick late and arrives at speed, then stops in one tick far beyond dec.
    dec = p.dec_q22
    room: I64 = 2 * dist - speed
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
