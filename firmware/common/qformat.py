"""Physical values to the firmware's Q formats: offline code (calibration builds), never the tick.

One rounding rule for every calibration: half up, as the tick's ``rshift_round``."""

from __future__ import annotations

import math


def q(value: float, frac_bits: int) -> int:
    """Physical value to Q``frac_bits``, rounded half up (the firmware's rounding rule)."""
    return math.floor(value * (1 << frac_bits) + 0.5)
