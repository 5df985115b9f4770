"""How every plant turns physical values into bus integers: the firmware's rounding rule.

The firmware rounds half up on every shift (``firmware/common/fixedpoint.py``); the plants round
sensor samples and demands the same way, so the bench has one rounding rule end to end (Python's
``round`` rounds half to even and is never used for bus values).
"""

from __future__ import annotations

import math


def round_half_up(x: float) -> int:
    """floor(x + 1/2): ties go towards +infinity."""
    return math.floor(x + 0.5)


def quantize(x: float, q_bits: int, lo: int, hi: int) -> int:
    """``x`` in format Q``q_bits``, rounded half up and clamped to ``[lo, hi]``."""
    raw = round_half_up(x * (1 << q_bits))
    return lo if raw < lo else hi if raw > hi else raw
