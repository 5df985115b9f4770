"""The target's C integer widths: the one table the firmware, the COM stack and the
width-checked mode share.

Annotations name them (``x: I64``, a state field ``int_q26: I32``); at run time they are plain
``int`` (no cost). ``int`` in an annotation of tick code means ``I32``, the target's natural
word. The width-checked mode (``firmware/checked.py``) enforces them; ``check_record`` does it
once for a built record (a calibration).

The rule the tick code follows: every named value fits its declared width; an expression is
evaluated in a 64-bit accumulator (``I64``), so every intermediate must fit that; saturation
(``firmware.common.fixedpoint``), never wrap-around, brings a wide intermediate back to the
width it is stored in.
"""
# fxp: tick  (runs in the ECU tick: integer-only, width-checked in the test suite)

from __future__ import annotations

I8 = I16 = I32 = I64 = U8 = U16 = U32 = U64 = int

WIDTH_RANGES: dict[str, tuple[int, int]] = {
    "I8": (-(1 << 7), (1 << 7) - 1), "U8": (0, (1 << 8) - 1),
    "I16": (-(1 << 15), (1 << 15) - 1), "U16": (0, (1 << 16) - 1),
    "I32": (-(1 << 31), (1 << 31) - 1), "U32": (0, (1 << 32) - 1),
    "I64": (-(1 << 63), (1 << 63) - 1), "U64": (0, (1 << 64) - 1),
}
WIDTH_RANGES["int"] = WIDTH_RANGES["I32"]

U16_MAX = (1 << 16) - 1
U32_MAX = (1 << 32) - 1


def inc_u16(n: int) -> int:
    """Saturating u16 increment (diagnostic counters)."""
    return n + 1 if n < U16_MAX else U16_MAX


def inc_u32(n: int) -> int:
    """Saturating u32 increment (diagnostic counters)."""
    return n + 1 if n < U32_MAX else U32_MAX
