"""Typed, grouped parameter declarations (target-independent): an ECU target's calibration and
a plant's physical parameters are both declared with it.

Each target declares its tunable parameters once, in the style of PX4's parameter files: a name,
a kind, a default, a group and a documentation string (which may hold the formula and the
source of the default). It lives in the shared layer because both sides use it: the firmware
(``firmware/<t>/calibration.py``) and the plant emulator (``plant_emulator/<t>/params.py``)
import only ``canlayer``. ``ParamSet`` checks user overrides against those declarations and the
cross-parameter ``Rule``\\ s, and renders the list for a command line (``format_table``) or as
JSON (``to_dict``).

Kinds and the values ``ParamSet.resolve`` returns:

=======  ===============================================  ==================
kind     accepted                                         resolved value
=======  ===============================================  ==================
``bool`` ``True``/``False``, ``0``/``1`` (also 0.0/1.0),  ``int`` 0 or 1
         ``"0" "1" "true" "false" "on" "off" "yes" "no"``
``enum`` a label (case-insensitive) or its exact index    ``int`` index
``int``  an integral number (or string) in ``[lo, hi]``   ``int``
``real`` a finite number (or string) in ``[lo, hi]``      ``float``
=======  ===============================================  ==================

Strings are parsed with a strict decimal grammar (``"1e3"`` yes; ``"1_0"``, ``"0x10"`` and
``"abc"`` no). Every refusal is a ``CalibrationError`` with a one-line message that starts with
the name of the parameter at fault.

Offline code: it runs when a calibration is built, never in the 1 ms tick, so it may use floats.
"""

from __future__ import annotations

import difflib
import math
import numbers
import re
import string
import textwrap
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

__all__ = [
    "KINDS",
    "CalibrationError",
    "Param",
    "ParamSet",
    "Row",
    "Rule",
    "at_most",
    "enum",
    "flag",
    "integer",
    "less_than",
    "not_equal",
    "real",
    "within",
]

KINDS = ("bool", "enum", "int", "real")
Value = int | float

_TRUE = frozenset({"1", "true", "on", "yes"})
_FALSE = frozenset({"0", "false", "off", "no"})
# Strict decimal grammar (ASCII digits only; no underscores, hex or surrounding junk). Python's
# float() would also take "1_0" and non-ASCII digits, which a calibration must not.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)
_INTEGER = re.compile(r"[+-]?[0-9]+", re.ASCII)
_NONFINITE = frozenset(
    s + w for s in ("", "+", "-") for w in ("nan", "inf", "infinity")
)
_SHOWN_MAX = 40


class CalibrationError(ValueError):
    """A calibration value or combination is refused; the message is one line."""


# ------------------------------------------------------------------------------ formatting
def fmt_number(v: float | int) -> str:
    """Short text for a number: ``%g`` when it round-trips, else the exact ``repr``."""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, int):
        return str(v)
    s = f"{v:g}"
    return s if math.isnan(v) or float(s) == v else repr(v)


def _shown(value: object) -> str:
    """A user-supplied value as it goes into a one-line message."""
    if isinstance(value, str):
        s = value.strip()
        if _DECIMAL.fullmatch(s) or s.lower() in _NONFINITE:
            text = s
        else:
            text = repr(value)
    elif isinstance(value, bool):
        text = repr(value)
    elif isinstance(value, int) and value.bit_length() > 128:
        text = f"an integer of {value.bit_length()} bits"  # str() of it may even be refused
    elif isinstance(value, numbers.Real):
        try:
            text = fmt_number(value if isinstance(value, int) else float(value))
        except (OverflowError, ValueError):
            text = repr(value)
    else:
        text = f"{type(value).__name__} {value!r}"
    text = text.replace("\n", "\\n").replace("\r", "\\r")
    return text if len(text) <= _SHOWN_MAX else text[: _SHOWN_MAX - 3] + "..."


def _label(name: object) -> str:
    """A (possibly bogus) parameter name, safe to start a one-line message with."""
    if isinstance(name, str) and name.isprintable() and name and not name.isspace():
        return name if len(name) <= 60 else name[:57] + "..."
    return _shown(name)


# ------------------------------------------------------------------------------ declaration
@dataclass(frozen=True)
class Param:
    """One tunable parameter. Prefer the helpers ``real``, ``integer``, ``flag``, ``enum``."""

    name: str
    kind: str  # "bool" | "enum" | "int" | "real"
    default: float | int | str  # enums: the label
    group: str  # e.g. "plant model", "position loop", "sensors"
    doc: str  # long description; may hold the formula and the source of the default
    unit: str = "-"
    lo: float | None = None  # required for int/real
    hi: float | None = None
    choices: tuple[str, ...] = ()  # enum labels; the stored value is the index (0..n-1)

    def __post_init__(self) -> None:
        def bad(why: str) -> ValueError:
            return ValueError(f"bad declaration of parameter {self.name!r}: {why}")

        if not (isinstance(self.name, str) and self.name.isidentifier()):
            raise bad("the name must be an identifier")
        if self.kind not in KINDS:
            raise bad(f"kind {self.kind!r} is not one of {', '.join(KINDS)}")
        if not self.group.strip() or not self.doc.strip():
            raise bad("a group and a doc are required")
        if self.kind in ("int", "real"):
            if self.lo is None or self.hi is None:
                raise bad(f"an {self.kind} needs lo and hi")
            if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo <= self.hi):
                raise bad(f"range [{self.lo}, {self.hi}] is not a finite interval")
            if self.kind == "int" and not (float(self.lo).is_integer()
                                           and float(self.hi).is_integer()):
                raise bad("an int needs integral bounds")
            if self.choices:
                raise bad("choices are for enums")
        else:
            if self.lo is not None or self.hi is not None:
                raise bad(f"a {self.kind} has no lo/hi")
        if self.kind == "enum":
            folded = [c.lower() for c in self.choices]
            if not self.choices or len(set(folded)) != len(folded):
                raise bad("an enum needs distinct labels (case-insensitively)")
            for c in self.choices:
                if not c or c != c.strip() or _DECIMAL.fullmatch(c):
                    raise bad(f"enum label {c!r} is empty, padded or looks like a number")
            if not isinstance(self.default, str):
                raise bad("an enum's default is one of its labels")
        elif self.kind == "bool" and self.choices:
            raise bad("choices are for enums")
        try:
            self.parse(self.default)
        except CalibrationError as exc:
            raise bad(f"default refused: {exc}") from None

    # -- values
    @property
    def default_value(self) -> Value:
        """The default as ``resolve`` returns it (flags 0/1, enums their index)."""
        return self.parse(self.default)

    def parse(self, value: object) -> Value:
        """A user value checked and converted to the resolved type; ``CalibrationError`` if not."""
        if self.kind == "bool":
            return self._parse_bool(value)
        if self.kind == "enum":
            return self._parse_enum(value)
        x = self._number(value)
        if isinstance(x, float) and not math.isfinite(x):
            raise CalibrationError(f"{self.name}: {_shown(value)} is not a finite number")
        if self.kind == "int":
            if isinstance(x, float):
                if not x.is_integer():
                    raise CalibrationError(
                        f"{self.name} is an integer{self._unit_note()}, got {_shown(value)}"
                    )
                x = int(x)
        elif isinstance(x, int):
            try:
                x = float(x)
            except OverflowError:
                raise CalibrationError(self._out_of_range(value)) from None
        assert self.lo is not None and self.hi is not None
        if not (self.lo <= x <= self.hi):
            raise CalibrationError(self._out_of_range(value))
        return x

    def format_value(self, value: Value | str) -> str:
        """A resolved value (or an enum label) as text: enums give the label."""
        if self.kind == "enum":
            return value if isinstance(value, str) else self.choices[int(value)]
        if isinstance(value, str):
            return value
        if self.kind == "bool":
            return str(int(value))
        return fmt_number(value)

    def range_text(self) -> str:
        """``[lo, hi]`` for numbers, ``a|b|c`` for enums, ``0|1`` for flags."""
        if self.kind == "enum":
            return "|".join(self.choices)
        if self.kind == "bool":
            return "0|1"
        assert self.lo is not None and self.hi is not None
        lo, hi = (int(self.lo), int(self.hi)) if self.kind == "int" else (self.lo, self.hi)
        return f"[{fmt_number(lo)}, {fmt_number(hi)}]"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (flags' default as a JSON bool, enums' as the label)."""
        default: object = self.default_value
        if self.kind == "bool":
            default = bool(default)
        elif self.kind == "enum":
            default = self.choices[int(default)]
        lo: object = self.lo
        hi: object = self.hi
        if self.kind == "int":
            lo, hi = int(self.lo or 0), int(self.hi or 0)
        return {"name": self.name, "kind": self.kind, "default": default, "unit": self.unit,
                "lo": lo, "hi": hi, "choices": list(self.choices), "group": self.group,
                "doc": " ".join(self.doc.split())}

    # -- helpers
    def _unit_note(self) -> str:
        return f" ({self.unit})" if self.unit not in ("", "-") else ""

    def _out_of_range(self, value: object) -> str:
        unit = f" {self.unit}" if self.unit not in ("", "-") else ""
        return f"{self.name}={_shown(value)} out of range {self.range_text()}{unit}"

    def _number(self, value: object) -> int | float:
        """int/real input: a number or a strict decimal string, bools refused."""
        what = "an integer" if self.kind == "int" else "a real number"
        if isinstance(value, bool):
            raise CalibrationError(f"{self.name} is {what}, got {value!r}")
        if isinstance(value, str):
            s = value.strip()
            if self.kind == "int" and len(s) <= 30 and _INTEGER.fullmatch(s):
                return int(s)  # longer ones go through float (inf: out of range); int() of
                #                thousands of digits would raise ValueError
            if s.lower() in _NONFINITE:
                return float(s)
            if _DECIMAL.fullmatch(s):
                x = float(s)
                if math.isinf(x):  # a finite literal too large for a float
                    raise CalibrationError(self._out_of_range(value))
                return x
            raise CalibrationError(f"{self.name}: {_shown(value)} is not a number")
        if isinstance(value, numbers.Integral):
            return int(value)
        if isinstance(value, numbers.Real):
            return float(value)
        raise CalibrationError(f"{self.name} is {what}, got {_shown(value)}")

    def _parse_bool(self, value: object) -> int:
        if isinstance(value, bool):
            return int(value)
        if isinstance(value, str):
            s = value.strip().lower()
            if s in _TRUE:
                return 1
            if s in _FALSE:
                return 0
            ok = _DECIMAL.fullmatch(s) is not None  # "1.0" like the number 1.0
            x: object = float(s) if ok else None
        else:
            x = value
        if isinstance(x, numbers.Real) and not isinstance(x, bool) and x in (0, 1):
            return int(x)
        raise CalibrationError(
            f"{self.name} is a flag: 0 or 1 (or true/false, on/off, yes/no), got {_shown(value)}"
            if isinstance(value, str) and x is None
            else f"{self.name} is a flag: 0 or 1, got {_shown(value)}"
        )

    def _parse_enum(self, value: object) -> int:
        n = len(self.choices)
        x: object = value
        if isinstance(value, str):
            s = value.strip().lower()
            for i, c in enumerate(self.choices):
                if c.lower() == s:
                    return i
            x = float(s) if _DECIMAL.fullmatch(s) else None
        if (isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)
                and float(x).is_integer() and 0 <= x < n):
            return int(x)
        raise CalibrationError(
            f"{self.name} is one of {', '.join(self.choices)} (or index 0..{n - 1}), "
            f"got {_shown(value)}"
        )


def real(name: str, unit: str, default: float, lo: float, hi: float, group: str,
         doc: str) -> Param:
    """A finite real number in ``[lo, hi]``."""
    return Param(name, "real", float(default), group, doc, unit, float(lo), float(hi))


def integer(name: str, unit: str, default: int, lo: int, hi: int, group: str,
            doc: str) -> Param:
    """An integer in ``[lo, hi]`` (counts, milliseconds, ...)."""
    return Param(name, "int", default, group, doc, unit, lo, hi)


def flag(name: str, default: bool | int, group: str, doc: str) -> Param:
    """An on/off switch, stored as 0 or 1."""
    if default not in (0, 1):
        raise ValueError(f"bad declaration of parameter {name!r}: a flag's default is 0 or 1")
    return Param(name, "bool", int(default), group, doc)


def enum(name: str, choices: Iterable[str], default_label: str, group: str, doc: str) -> Param:
    """One of ``choices``, stored as its index."""
    return Param(name, "enum", default_label, group, doc, choices=tuple(choices))


# ------------------------------------------------------------------------------ rules
@dataclass(frozen=True)
class Rule:
    """A consistency condition over resolved values, checked after every value is resolved.

    ``predicate`` gets the resolved values of ``names`` in order and returns whether they are
    consistent. ``message`` says what is required; ``{name}`` fields become ``name=value`` (enum
    values as labels). A message that does not begin with such a field is prefixed with all the
    ``name=value`` pairs, so every refusal starts with a parameter name and shows the values.
    """

    names: tuple[str, ...]
    predicate: Callable[..., bool]
    message: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(self.names))
        if not self.names:
            raise ValueError("a rule needs at least one parameter name")
        fields = {f for _, f, _, _ in string.Formatter().parse(self.message) if f is not None}
        if not fields <= set(self.names):
            raise ValueError(f"rule message {self.message!r} names {sorted(fields)} "
                             f"outside {list(self.names)}")

    def violation(self, values: Mapping[str, Value], params: Mapping[str, Param]) -> str | None:
        """The one-line refusal, or ``None`` if the values satisfy the rule."""
        if self.predicate(*(values[n] for n in self.names)):
            return None
        pairs = {n: f"{n}={params[n].format_value(values[n])}" for n in self.names}
        text = self.message.format_map(pairs)
        if not any(self.message.startswith("{" + n + "}") for n in self.names):
            text = f"{', '.join(pairs.values())}: {text}"
        return " ".join(text.split())


def _why(text: str, why: str) -> str:
    return f"{text} ({why})" if why else text


def less_than(a: str, b: str, why: str = "") -> Rule:
    """``a < b``."""
    return Rule((a, b), lambda x, y: x < y, _why(f"{{{a}}} must be less than {{{b}}}", why))


def at_most(a: str, b: str, why: str = "") -> Rule:
    """``a <= b``."""
    return Rule((a, b), lambda x, y: x <= y, _why(f"{{{a}}} must not exceed {{{b}}}", why))


def not_equal(a: str, b: str, why: str = "") -> Rule:
    """``a != b``."""
    return Rule((a, b), lambda x, y: x != y, _why(f"{{{a}}} must differ from {{{b}}}", why))


def within(name: str, lo: str, hi: str, why: str = "") -> Rule:
    """``lo <= name <= hi`` where both bounds are parameters too."""
    return Rule((name, lo, hi), lambda x, a, b: a <= x <= b,
                _why(f"{{{name}}} must lie within [{{{lo}}}, {{{hi}}}]", why))


# ------------------------------------------------------------------------------ the set
class Row(NamedTuple):
    """One line of ``ParamSet.table()``, every field as text."""

    name: str
    kind: str
    default: str
    unit: str
    range: str
    group: str
    doc: str


class ParamSet:
    """A target's declared parameters and consistency rules.

    Iterating yields the ``Param``\\ s in declaration order; ``pset[name]`` is one of them.
    A declaration whose defaults break a rule is refused at construction (``ValueError``).
    """

    def __init__(self, params: Iterable[Param], rules: Iterable[Rule] = ()) -> None:
        self.params: tuple[Param, ...] = tuple(params)
        self.rules: tuple[Rule, ...] = tuple(rules)
        self._by_name: dict[str, Param] = {}
        for p in self.params:
            if p.name in self._by_name:
                raise ValueError(f"parameter {p.name!r} declared twice")
            self._by_name[p.name] = p
        for r in self.rules:
            missing = [n for n in r.names if n not in self._by_name]
            if missing:
                raise ValueError(f"rule {r.message!r} refers to undeclared {missing}")
        try:
            self.resolve()
        except CalibrationError as exc:
            raise ValueError(f"the default values break a rule: {exc}") from None

    # -- container
    def __iter__(self) -> Iterator[Param]:
        return iter(self.params)

    def __len__(self) -> int:
        return len(self.params)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> Param:
        return self._by_name[name]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def groups(self) -> tuple[str, ...]:
        """Group names in order of first declaration."""
        return tuple(dict.fromkeys(p.group for p in self.params))

    def suggest(self, name: str, n: int = 3) -> list[str]:
        """The declared names closest to ``name`` (``difflib``), best first."""
        return difflib.get_close_matches(name, self.names, n=n, cutoff=0.6)

    def lookup(self, name: object) -> Param:
        """``pset[name]``, but an unknown name is a ``CalibrationError`` with suggestions."""
        p = self._by_name.get(name) if isinstance(name, str) else None
        if p is None:
            close = self.suggest(name) if isinstance(name, str) else []
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise CalibrationError(f"{_label(name)} is not a known parameter{hint}")
        return p

    # -- values
    def defaults(self) -> dict[str, Value]:
        return {p.name: p.default_value for p in self.params}

    def resolve(self, overrides: Mapping[str, object] | None = None) -> dict[str, Value]:
        """Defaults with ``overrides`` parsed and applied, then every rule checked.

        Raises ``CalibrationError`` (one line, starting with the parameter's name) for the first
        unknown name, badly typed or out-of-range value, or broken rule.
        """
        values = self.defaults()
        for name, raw in (overrides or {}).items():
            values[name] = self.lookup(name).parse(raw)
        self.check(values)
        return values

    def check(self, values: Mapping[str, Value]) -> None:
        """Checks the rules on a complete set of resolved values."""
        for r in self.rules:
            msg = r.violation(values, self._by_name)
            if msg is not None:
                raise CalibrationError(msg)

    # -- listing
    def table(self) -> list[Row]:
        """One row per parameter: name, kind, default (label for enums), unit, range or
        choices, group, doc (whitespace collapsed)."""
        return [Row(p.name, p.kind, p.format_value(p.default_value), p.unit, p.range_text(),
                    p.group, " ".join(p.doc.split())) for p in self.params]

    def format_table(self, width: int = 100) -> str:
        """The rows grouped by group (in declaration order), columns aligned, the meaning
        wrapped to ``width`` (at least 40 characters of it per line)."""
        rows = self.table()
        head = Row("name", "type", "default", "unit", "range/choices", "group", "meaning")
        cols = ("name", "kind", "default", "unit", "range")
        w = {c: max(len(getattr(r, c)) for r in [head, *rows]) for c in cols}
        indent = "  "

        def fixed(r: Row) -> str:
            return indent + "  ".join(getattr(r, c).ljust(w[c]) for c in cols) + "  "

        lead = len(fixed(head))
        doc_w = max(40, width - lead)
        lines = [fixed(head) + head.doc]
        for g in self.groups():
            lines += ["", f"{g}:"]
            for r in rows:
                if r.group != g:
                    continue
                wrapped = textwrap.wrap(r.doc, doc_w, break_on_hyphens=False) or [""]
                lines.append(fixed(r) + wrapped[0])
                lines += [" " * lead + more for more in wrapped[1:]]
        return "\n".join(line.rstrip() for line in lines) + "\n"

    def to_dict(self) -> list[dict[str, Any]]:
        """JSON-ready list, one dict per parameter (see ``Param.to_dict``), plus nothing else."""
        return [p.to_dict() for p in self.params]
