"""The target's C integer widths: the one table the firmware, the COM stack and the
width-checked mode (``canlayer.checked``) share.

Annotations name them (``x: I64``, a state field ``int_q26: I32``); at run time they are plain
``int`` (no cost). ``int`` in an annotation of tick code means ``I32``, the target's natural
word. The rule the tick code follows: every named value fits its declared width; an expression
is evaluated in a 64-bit accumulator, so every intermediate must fit ``I64``; saturation
(``firmware.common.fixedpoint``), never wrap-around, brings a wide intermediate back to the width
it is stored in. ``check_record`` applies the table once to a built record (a calibration).

Pure data and one offline helper: importing it loads no tick code (the checker imports it).
"""

from __future__ import annotations

import dataclasses

I8 = I16 = I32 = I64 = U8 = U16 = U32 = U64 = int

WIDTH_RANGES: dict[str, tuple[int, int]] = {
    "I8": (-(1 << 7), (1 << 7) - 1), "U8": (0, (1 << 8) - 1),
    "I16": (-(1 << 15), (1 << 15) - 1), "U16": (0, (1 << 16) - 1),
    "I32": (-(1 << 31), (1 << 31) - 1), "U32": (0, (1 << 32) - 1),
    "I64": (-(1 << 63), (1 << 63) - 1), "U64": (0, (1 << 64) - 1),
}

U16_MAX = WIDTH_RANGES["U16"][1]
U32_MAX = WIDTH_RANGES["U32"][1]


class RecordError(ValueError):
    """A record field that is not an int of its declared width (one line)."""


def _widths(annotation: str) -> tuple[str, bool]:
    """``("I16", False)`` for ``"I16"``, ``("I16", True)`` for ``"tuple[I16, ...]"``."""
    a = annotation.replace(" ", "")
    if a.startswith("tuple[") and a.endswith(",...]"):
        return a[len("tuple["):-len(",...]")], True
    return a, False


def check_record(record: object, what: str = "") -> None:
    """Every field of the dataclass ``record`` is an ``int`` (``bool`` refused) inside the width
    its annotation names (``int`` = I32; ``tuple[W, ...]`` element-wise; ``bool`` a 0/1 flag);
    nested records are checked the same way. Raises RecordError.

    Run when a calibration is built: a float, a bool or an out-of-width value in a parameter
    record is refused there, never found in the tick.
    """
    name = what or type(record).__name__
    for f in dataclasses.fields(record):  # type: ignore[arg-type]
        sub = getattr(record, f.name)
        if dataclasses.is_dataclass(sub) and not isinstance(sub, type):
            check_record(sub, f"{name}.{f.name}")  # a nested record (a calibration's blocks)
            continue
        width, is_tuple = _widths(str(f.type))
        width = "I32" if width == "int" else width
        if width == "bool":  # a flag: 0 or 1 (resolved flags are ints)
            if getattr(record, f.name) not in (0, 1) or type(getattr(record, f.name)) is float:
                raise RecordError(f"{name}.{f.name} must be a flag 0 or 1, got "
                                  f"{getattr(record, f.name)!r}")
            continue
        if width not in WIDTH_RANGES:
            raise RecordError(f"{name}.{f.name}: annotation {f.type!r} is not a declared width")
        lo, hi = WIDTH_RANGES[width]
        value = getattr(record, f.name)
        items = value if is_tuple else (value,)
        if is_tuple and not isinstance(value, tuple):
            raise RecordError(f"{name}.{f.name} must be a tuple of {width}, got {value!r}")
        for v in items:
            if type(v) is not int:
                raise RecordError(f"{name}.{f.name} must be an int ({width}), got "
                                  f"{type(v).__name__} {v!r}")
            if not lo <= v <= hi:
                raise RecordError(f"{name}.{f.name} = {v} does not fit {width} [{lo}, {hi}]")
