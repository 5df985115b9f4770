"""Velocity estimate from successive positions: a first-order filter on differences."""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32, I64
from canlayer.timebase import TICK_HZ
from firmware.common.blocks.filters import lowpass_init, lowpass_out, lowpass_step
from firmware.common.fixedpoint import div_round

GAP_MAX = 1 << 15  # ticks without a sample counted at most (a longer gap is a stale estimate)


@dataclass(frozen=True, slots=True)
class VelocityParams:
    alpha_q15: I32  # first-order filter on position differences, T/(tau+T) in Q15


@dataclass(slots=True)
class VelocityState:
    prev_pos_q8: I16 = 0
    filt: I64 = 0
    primed: bool = False
    gap: I32 = 0  # ticks since prev_pos_q8 was sampled


def velocity_step(p: VelocityParams, s: VelocityState, pos_q8: I16, fresh: bool = True) -> I32:
    """Filtered velocity in %/s Q8 from successive positions (difference * TICK_HZ).

    ``fresh`` False: no new position sample this tick (the sensor frame was rejected or is
    late, so ``pos_q8`` is the held old one). The estimate then holds, and the next sample's
    difference is spread over the ticks it spans. Treating a held sample as a new one would
    read the gap as zero speed and the catch-up as a speed spike of (gap + 1) x, which the
    derivative term turns into a current kick proportional to Kd (so to the inertia).

    Widths: two I16 positions differ by less than 2^16, times 1000 is under 2^26 (I32).
    """
    if not s.primed:
        s.prev_pos_q8 = pos_q8
        s.filt = lowpass_init(0)
        s.primed = True
        s.gap = 0
    if s.gap < GAP_MAX:
        s.gap += 1
    if not fresh:
        return lowpass_out(s.filt)
    raw_q8: I32 = (pos_q8 - s.prev_pos_q8) * TICK_HZ
    if s.gap > 1:
        raw_q8 = div_round(raw_q8, s.gap)
    s.gap = 0
    s.prev_pos_q8 = pos_q8
    s.filt = lowpass_step(s.filt, raw_q8, p.alpha_q15)
    return lowpass_out(s.filt)
