"""The bench's base tick: the one definition of the 1 ms period.

Every cycle time in the DBCs is a whole number of ticks (``canlayer.dbc`` refuses others), the
ECU's executive runs its base task once per tick, the plant integrates one tick per step and the
realtime drivers sleep to tick deadlines. The loop rate is a constant, not a parameter: every
gain the calibrations compute is designed for it (rusEFI's reasoning for its fixed ETB rate).
"""

from __future__ import annotations

TICK_US = 1000
"""Base tick, microseconds (seed: ECU sample time 1 ms)."""
TICK_HZ = 1_000_000 // TICK_US
"""Ticks per second (integer: the firmware scales per-tick quantities by it)."""
TICK_NS = TICK_US * 1000
"""Base tick, nanoseconds (realtime drivers)."""
TICK_S = TICK_US / 1_000_000
"""Base tick, seconds (float: plant models, profiles, reports; never the firmware tick)."""


def ms_to_ticks(ms: int) -> int:
    """Whole ticks in ``ms`` milliseconds; refuses a time that is not a whole number of ticks."""
    us = int(ms) * 1000
    if us % TICK_US:
        raise ValueError(f"{ms} ms is not a whole number of {TICK_US} us ticks")
    return us // TICK_US
