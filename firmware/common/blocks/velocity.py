"""Velocity estimate from successive positions: a first-order filter on differences."""
# fxp: tick  (runs in the ECU tick: integer-only, width-checked in the test suite)

from __future__ import annotations

from dataclasses import dataclass

from canlayer.timebase import TICK_HZ
from firmware.common.blocks.filters import lowpass_init, lowpass_out, lowpass_step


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
