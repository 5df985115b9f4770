"""Width-checked mode: run-time checks that the tick code's integers fit their C widths.

Python ints never overflow; an ECU's do. In checked mode an import hook rewrites the AST of every
tick-code module (``canlayer``'s COM, E2E and codec, and ``firmware``) that carries the marker
comment ``# fxp: tick`` (a whole line, at column 0, before the module's first ``def``/``class``;
by convention just after the docstring) so that, at run time:

1. every arithmetic intermediate (the result of a ``BinOp`` ``+ - * // % ** << >> & | ^`` or
   ``/``, and of a ``UnaryOp`` ``- + ~``) is an ``int`` (or ``bool``) inside I64, the 64-bit
   accumulator; an operation with an unsigned 64-bit operand (a name declared ``U64``, a
   ``U64(x)`` cast, or an operation on one, as C's usual arithmetic conversions make it
   ``uint64_t``) must be inside U64 instead; a cast ``W(x)`` to a declared width checks ``x``;
   a float, complex, Decimal, Fraction, numpy scalar or other non-int *number* is a
   violation. Non-numeric results (tuple/str/bytes concatenation, ``Path / str``...) are not
   checked;
2. every store to a name (``=``, annotated ``=``, ``op=``, ``for`` targets, tuple unpacking,
   walrus, comprehension targets) holds a value inside the width declared for that name: the
   annotation of the local or parameter (``x: I32``; any name of
   ``canlayer.intwidth.WIDTH_RANGES``; ``int`` means I32, ``bool`` means bool or 0/1),
   default I32 for unannotated ints. Names declared ``global`` take the module-level annotation
   (default I32). Other non-int values are not checked, but a non-int number is a violation;
3. ``obj.attr = v`` and ``obj.attr op= v`` are checked against the width declared for ``attr``
   in the class annotations along ``type(obj).__mro__`` (strings such as ``"I64"``,
   ``"tuple[I16, ...]"``; also ``self.attr: I16 = ...`` in the class's own methods), default I32;
   ``tuple[...]`` annotations are checked element-wise;
4. at entry of each function the parameters, and at each ``return`` the value, are checked
   against their annotations (``tuple[I32, I32]`` element-wise, ``-> None`` unchecked);
5. ``a[i] = v`` and ``a[i] op= v`` of an int: I32, or U8 when ``a`` is a ``bytearray``.

Comparisons, boolean operators, conditional expressions, calls and attribute reads are not
checked themselves. Only code that runs inside functions (``def`` and ``lambda`` bodies) is
rewritten: module and class bodies run once at import, which is the target's compile time
(``(1 << 64) - 1`` in a module constant is fine).

A violation is appended to a module-level list (``violations()``, cleared by ``reset()``) and
raised as ``WidthError`` (an ``ArithmeticError``); the executive catches it like any task
exception and puts the ECU into its safe state. Test harnesses assert
``checked.violations() == []``. ``set_raising(False)`` records without raising, to survey every
site a run reaches in one go.

Checked mode is on when the environment variable ``HIL_FXP_CHECK`` is ``"1"``:
``canlayer/__init__.py`` then calls ``install()`` before any ``canlayer.*`` submodule is
imported, and ``firmware/__init__.py`` imports ``canlayer`` first, so every tick module is
loaded through the hook; child processes inherit the variable. ``install()`` only affects
modules imported *after* it: a module that is already in ``sys.modules`` is not re-imported,
so call it early. Production mode (the variable unset) never imports this module and runs the
normal code.

The rewritten code keeps the original semantics: each original expression is evaluated once and
in the original order, ``op=`` keeps in-place semantics (``__iadd__`` & co.), short
circuits are untouched, and the checks return the checked value unchanged. The code is compiled
with the real file name and line numbers (tracebacks and coverage stay right), never from or into
the ``.pyc`` cache. The checker's helpers are bound as globals of the rewritten module under
names of the form ``__fx_*__`` (dunder names are not mangled inside classes); a module that uses
that prefix itself is refused.

API: ``install(prefixes, exclude)`` / ``uninstall()`` / ``is_active()``; ``violations()``,
``reset()``, ``dropped()``, ``set_raising()``; ``is_checked(module)``; ``WidthError``;
``marker_line(source)`` and ``transform_source(...)`` (to look at what a module becomes:
``ast.unparse(transform_source(src, path, path)[0])``).

Cost: roughly 5x on a small arithmetic function and 6x on a whole ETB tick with every tick
module rewritten (~12 -> ~75 us); each check is one call of a module-level helper.

Known limits: ``int(a.__truediv__(b))`` is not seen when the float never reaches arithmetic or a
store (the static scan in ``tests/platform/test_tick_purity.py`` covers it); ``with ... as``,
``except ... as``, ``match`` captures, ``del`` and slice assignments are not checked; the
parameter check of a generator function runs at its first ``next()``; dataclass-generated
``__init__`` methods are not rewritten (their fields are checked when tick code stores them);
``& | ^ >> %`` of two already-checked operands is not checked again (two ints inside I64 give
one inside I64), which would only miss a non-numeric object whose operator returns a float.
"""

from __future__ import annotations

import ast
import importlib.abc
import importlib.machinery
import importlib.util
import operator
import os
import re
import sys
from collections import deque
from typing import Any, NamedTuple

from canlayer.intwidth import WIDTH_RANGES  # pure data: importing it loads no tick code

ENV_VAR = "HIL_FXP_CHECK"
MARKER = "# fxp: tick"
HELPER_PREFIX = "__fx_"
MAX_RECORDS = 10_000

I32_LO, I32_HI = WIDTH_RANGES["I32"]
I64_LO, I64_HI = WIDTH_RANGES["I64"]
U64_LO, U64_HI = WIDTH_RANGES["U64"]


class WidthError(ArithmeticError):
    """A value outside its declared C width, or a non-int number, in checked tick code."""


class Violation(NamedTuple):
    site: str  # "path/relative/to/repo.py:LINE"
    what: str  # e.g. "I32 local 'inc' = 2147483648"
    value: object


_VIOLATIONS: list[Violation] = []
_dropped = 0
_raising = True


def violations() -> list[Violation]:
    """Every violation recorded since the last ``reset()`` (a copy; at most MAX_RECORDS)."""
    return list(_VIOLATIONS)


def dropped() -> int:
    """Violations raised but not recorded because the list was full."""
    return _dropped


def reset() -> None:
    global _dropped
    _VIOLATIONS.clear()
    _dropped = 0


def set_raising(flag: bool) -> bool:
    """``False``: record violations and carry on (a survey of every site one run reaches; the
    run then continues with the out-of-width value, so later records may be consequences).
    ``True`` (the default): raise ``WidthError``. Returns the previous setting."""
    global _raising
    old, _raising = _raising, bool(flag)
    return old


# ----------------------------------------------------------------------------- width specs
class Spec:
    """What a value stored in one place must satisfy.

    ``kind``: ``"int"`` (a declared width), ``"bool"`` (bool or 0/1), ``"default"`` (ints I32,
    other non-int numbers violate, everything else passes), ``"tuple"`` (a tuple is checked
    element-wise, anything else as ``default``) or ``"none"`` (unchecked).
    """

    __slots__ = ("kind", "label", "lo", "hi", "elems", "rest")

    def __init__(self, kind: str, label: str, lo: int = I32_LO, hi: int = I32_HI,
                 elems: tuple[Spec, ...] = (), rest: Spec | None = None) -> None:
        self.kind = kind
        self.label = label
        self.lo = lo
        self.hi = hi
        self.elems = elems  # fixed-length tuple elements
        self.rest = rest  # homogeneous tuple element (tuple[X, ...])

    def elem(self, i: int) -> Spec:
        if self.rest is not None:
            return self.rest
        return self.elems[i] if i < len(self.elems) else DEFAULT

    def __repr__(self) -> str:
        return f"Spec({self.label})"


WIDTHS = {name: Spec("int", name, lo, hi) for name, (lo, hi) in WIDTH_RANGES.items()}
DEFAULT = Spec("default", "I32")
BOOL = Spec("bool", "bool", 0, 1)
NONE = Spec("none", "unchecked")
_TUPLE_NAMES = frozenset({"tuple", "Tuple"})
_WRAPPER_NAMES = frozenset({"Optional", "Final", "ClassVar", "Annotated", "Required",
                            "NotRequired", "ReadOnly"})


def _ann_name(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):  # fixedpoint.I32, typing.Tuple
        return node.attr
    return None


def spec_from_ann(node: ast.expr | None) -> Spec:
    """The spec an annotation AST declares (never evaluates it)."""
    if node is None:
        return DEFAULT
    if isinstance(node, ast.Constant):
        if node.value is None:
            return NONE
        if isinstance(node.value, str):
            return spec_from_str(node.value)
        return DEFAULT
    name = _ann_name(node)
    if name is not None:
        if name in WIDTHS:
            return WIDTHS[name]
        if name == "int":
            return DEFAULT
        if name == "bool":
            return BOOL
        return DEFAULT
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr):
        return _union([node.left, node.right])
    if isinstance(node, ast.Subscript):
        base = _ann_name(node.value)
        args = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
        if base in _TUPLE_NAMES:
            if len(args) == 2 and isinstance(args[1], ast.Constant) and args[1].value is ...:
                rest = spec_from_ann(args[0])
                return Spec("tuple", f"tuple[{rest.label}, ...]", rest=rest)
            elems = tuple(spec_from_ann(a) for a in args)
            return Spec("tuple", "tuple[" + ", ".join(e.label for e in elems) + "]",
                        elems=elems)
        if base in _WRAPPER_NAMES:
            return spec_from_ann(args[0])
        if base == "Union":
            return _union(args)
    return DEFAULT


def _union(members: list[ast.expr]) -> Spec:
    flat: list[ast.expr] = []
    todo = list(members)
    while todo:
        m = todo.pop(0)
        if isinstance(m, ast.BinOp) and isinstance(m.op, ast.BitOr):
            todo[:0] = [m.left, m.right]
        else:
            flat.append(m)
    specs = [s for s in (spec_from_ann(m) for m in flat) if s is not NONE]
    if len(specs) == 1:
        return specs[0]
    return DEFAULT if specs else NONE


_STR_SPECS: dict[str, Spec] = {}


def spec_from_str(text: str) -> Spec:
    spec = _STR_SPECS.get(text)
    if spec is None:
        try:
            spec = spec_from_ann(ast.parse(text, mode="eval").body)
        except SyntaxError:
            spec = DEFAULT
        _STR_SPECS[text] = spec
    return spec


def spec_from_runtime(ann: object) -> Spec:
    """Spec of a class annotation as stored in ``__annotations__`` (a string, or a type when the
    defining module lacks ``from __future__ import annotations``)."""
    if isinstance(ann, str):
        return spec_from_str(ann)
    if ann is int:
        return DEFAULT
    if ann is bool:
        return BOOL
    if ann is None or ann is type(None):
        return NONE
    if isinstance(ann, type):
        return DEFAULT
    return spec_from_str(repr(ann).replace("typing.", ""))


# ----------------------------------------------------------------------------- value classes
_INT, _NUMBER, _OTHER = 0, 1, 2


class _Kinds(dict[type, int]):
    """type -> _INT / _NUMBER / _OTHER, computed on first sight (``_KINDS[t]`` is a plain
    subscript, no call, on the fast paths).

    A number is a float or complex subclass or any type convertible with ``__float__`` or
    ``__complex__`` (Decimal, Fraction, numpy scalars). Deliberately no ``numbers`` ABC check:
    it runs in the tick, and must not call into ``abc``/``_abc`` (tests/test_tick_integer_only.py
    allows only firmware code and builtins there, in checked mode too)."""

    def __missing__(self, t: type) -> int:
        if issubclass(t, int):
            k = _INT
        elif (issubclass(t, float | complex) or hasattr(t, "__float__")
              or hasattr(t, "__complex__")):
            k = _NUMBER
        else:
            k = _OTHER
        self[t] = k
        return k


_KINDS = _Kinds({
    int: _INT, bool: _INT, float: _NUMBER, complex: _NUMBER,
    str: _OTHER, bytes: _OTHER, bytearray: _OTHER, tuple: _OTHER, list: _OTHER,
    dict: _OTHER, set: _OTHER, frozenset: _OTHER, type(None): _OTHER, deque: _OTHER,
    memoryview: _OTHER, range: _OTHER, slice: _OTHER, type: _OTHER,
})


def _kind_of(t: type) -> int:
    return _KINDS[t]


class _Problem(NamedTuple):
    label: str  # the violated width ("I32", "bool") or the type of a non-int number
    number: bool  # a non-int number (float, ...) rather than an int out of range
    suffix: str  # "[1]" for a tuple element
    value: object


def _problem(v: object, spec: Spec) -> _Problem | None:
    """None when ``v`` satisfies ``spec``, else what is wrong."""
    if spec.kind == "none":
        return None
    k = _kind_of(type(v))
    if k == _INT:
        if spec.lo <= v <= spec.hi:  # type: ignore[operator]
            return None
        return _Problem("I32" if spec.kind == "tuple" else spec.label, False, "", v)
    if k == _NUMBER:
        return _Problem(type(v).__name__, True, "", v)
    if spec.kind == "tuple" and isinstance(v, tuple):
        for i, e in enumerate(v):
            p = _problem(e, spec.elem(i))
            if p is not None:
                return p._replace(suffix=f"[{i}]{p.suffix}")
    return None


# ----------------------------------------------------------------------------- sites
class _Site:
    __slots__ = ("loc", "kind", "name", "spec", "params")

    def __init__(self, loc: str, kind: str, name: str, spec: Spec,
                 params: tuple[tuple[str, Spec], ...] = ()) -> None:
        self.loc = loc  # "path.py:LINE"
        self.kind = kind  # "local", "attribute", "return value of", "BinOp", ...
        self.name = name  # variable / attribute / function / operator name
        self.spec = spec
        self.params = params


_SITES: list[_Site] = []


def _new_site(site: _Site) -> int:
    _SITES.append(site)
    return len(_SITES) - 1


def _violate(loc: str, what: str, value: object) -> None:
    global _dropped
    if len(_VIOLATIONS) < MAX_RECORDS:
        _VIOLATIONS.append(Violation(loc, what, value))
    else:
        _dropped += 1
    if _raising:
        raise WidthError(f"{loc}: {what}")


def _describe(site: _Site, p: _Problem, name: str | None = None, func: str = "") -> str:
    """``"I32 local 'inc' = 2147483648"``, ``"float in attribute Cfg.x = 0.5"``, ..."""
    label, is_number, suffix, value = p
    prefix = f"{label} in" if is_number else label
    k = site.kind
    n = site.name if name is None else name
    if k in ("local", "global", "nonlocal", "comprehension variable"):
        where = f"{k} '{n}'{suffix}"
    elif k == "parameter":
        where = f"parameter '{n}'{suffix} of {func}()"
    elif k == "return":
        where = f"return value of {n}(){suffix}"
    elif k == "attribute":
        where = f"attribute {n}{suffix}"
    else:  # item
        where = f"item of {n}{suffix}"
    return f"{prefix} {where} = {value!r}"


# ----------------------------------------------------------------------------- run-time helpers
# Bound into each rewritten module as ``__fx_<name>__``. The fast path of each is one type test
# and one chained comparison; everything else goes to the slow functions below.
def _op(r: Any, site: int) -> Any:
    if type(r) is int and -9223372036854775808 <= r <= 9223372036854775807:
        return r
    return _op_slow(r, site)


def _opu(r: Any, site: int) -> Any:
    """An operation on an unsigned 64-bit operand (C: ``uint64_t`` arithmetic)."""
    if type(r) is int and 0 <= r <= 18446744073709551615:
        return r
    return _op_slow(r, site, U64_LO, U64_HI, "U64")


def _op_slow(r: Any, site: int, lo: int = -(1 << 63), hi: int = (1 << 63) - 1,
             label: str = "I64") -> Any:
    k = _kind_of(type(r))
    if k == _OTHER:
        return r  # tuple/str/bytes concatenation, repetition, formatting: not arithmetic
    s = _SITES[site]
    if k == _INT:
        if lo <= r <= hi:
            return r
        _violate(s.loc, f"{label} intermediate ({s.kind} {s.name}) = {r!r}", r)
        return r
    if s.kind == "BinOp" and s.name in ("Pow", "Div"):
        what = f"{type(r).__name__} result of BinOp {s.name} = {r!r}"
    else:
        what = f"{type(r).__name__} operand in {s.kind} {s.name} (result {r!r})"
    _violate(s.loc, what, r)
    return r


def _st(v: Any, site: int, lo: int, hi: int) -> Any:
    """A name store (also the post-check of ``name op= v``): returns ``v``."""
    if type(v) is int and lo <= v <= hi:
        return v
    s = _SITES[site]
    p = _problem(v, s.spec)
    if p is not None:
        _violate(s.loc, _describe(s, p), p.value)
    return v


def _ok(v: Any, site: int, lo: int, hi: int) -> bool:
    """Comprehension target check (an always-true ``if`` clause)."""
    if not (type(v) is int and lo <= v <= hi):
        _st(v, site, lo, hi)
    return True


def _ret(v: Any, site: int, lo: int, hi: int) -> Any:
    if type(v) is int and lo <= v <= hi:
        return v
    s = _SITES[site]
    p = _problem(v, s.spec)
    if p is not None:
        _violate(s.loc, _describe(s, p), p.value)
    return v


def _args(site: int, *values: Any) -> None:
    """Parameter check at function entry (the generic form; see ``_args_checker``)."""
    s = _SITES[site]
    for v, (name, spec) in zip(values, s.params, strict=True):
        if type(v) is int and spec.lo <= v <= spec.hi:
            continue
        if _KINDS[type(v)] == _OTHER and spec.kind != "tuple":
            continue
        p = _problem(v, spec)
        if p is not None:
            _violate(s.loc, _describe(s, p, name, s.name), p.value)


def _args_checker(site: int) -> Any:
    """A parameter checker specialised for one function: one call, the bounds inlined, and
    ``_args`` only when some value is not an in-range int (or, for a parameter whose declared
    type is not a width, not a non-number)."""
    params = _SITES[site].params
    names = [f"v{i}" for i in range(len(params))]
    conds = []
    for v, (_, spec) in zip(names, params, strict=True):
        if spec.kind == "tuple":
            conds.append("False")
            continue
        c = f"(type({v}) is int and {spec.lo} <= {v} <= {spec.hi})"
        if spec.kind == "default":
            c = f"({c} or K[type({v})] == {_OTHER})"
        conds.append(c)
    arglist = ", ".join(names)
    src = (f"def check_{site}({arglist}):\n"
           f"    if {' and '.join(conds)}:\n"
           f"        return None\n"
           f"    slow({site}, {arglist})\n")
    ns: dict[str, Any] = {"K": _KINDS, "slow": _args, "int": int, "type": type}
    # Compiled as code of this file, placed on the lines of this function, so that profilers,
    # coverage and tests/test_tick_integer_only.py see checker code in firmware/checked.py.
    pad = "\n" * (_args_checker.__code__.co_firstlineno - 1)
    exec(compile(pad + src, __file__, "exec"), ns)
    return ns[f"check_{site}"]


# extra declarations from ``self.attr: T = ...`` in a class's own methods (a plain dict: the
# tick reads it, and a WeakKeyDictionary would run weakref.py code there)
_EXTRA_ANN: dict[type, dict[str, Spec]] = {}


class _AttrSpecs(dict[str, Spec]):
    """attr -> Spec of one class (MRO annotations, then ``self.attr: T``), cached."""

    def __init__(self, cls: type) -> None:
        super().__init__()
        self.cls = cls

    def __missing__(self, attr: str) -> Spec:
        spec = DEFAULT
        for klass in self.cls.__mro__:
            ann = vars(klass).get("__annotations__")
            if isinstance(ann, dict) and attr in ann:
                spec = spec_from_runtime(ann[attr])
                break
            extra = _EXTRA_ANN.get(klass)
            if extra is not None and attr in extra:
                spec = extra[attr]
                break
        self[attr] = spec
        return spec


class _ClassSpecs(dict[type, _AttrSpecs]):
    def __missing__(self, cls: type) -> _AttrSpecs:
        per = self[cls] = _AttrSpecs(cls)
        return per


_ATTR_SPECS = _ClassSpecs()


def _attr_spec(cls: type, attr: str) -> Spec:
    return _ATTR_SPECS[cls][attr]


def _prepare_class(cls: type) -> None:
    """Fill the spec cache of every attribute ``cls`` declares (nested classes too)."""
    per = _ATTR_SPECS[cls]
    for klass in cls.__mro__:
        ann = vars(klass).get("__annotations__")
        for attr in (ann if isinstance(ann, dict) else ()):
            per[attr]  # noqa: B018 - fills the cache
        for attr in _EXTRA_ANN.get(klass, {}):
            per[attr]  # noqa: B018
        for inner in vars(klass).values():
            if isinstance(inner, type) and inner.__qualname__.startswith(cls.__qualname__ + "."):
                _prepare_class(inner)


def _attr(obj: Any, attr: str, v: Any, site: int) -> Any:
    """``obj.attr = v``: returns ``v`` after checking it against ``type(obj)``'s declaration."""
    t = type(v)
    if t is int:
        spec = _ATTR_SPECS[type(obj)][attr]
        if spec.lo <= v <= spec.hi:
            return v
    elif t is not tuple and _KINDS[t] == _OTHER:
        return v
    else:
        spec = _ATTR_SPECS[type(obj)][attr]
    p = _problem(v, spec)
    if p is not None:
        s = _SITES[site]
        _violate(s.loc, _describe(s, p, f"{type(obj).__name__}.{attr}"), p.value)
    return v


def _sub(obj: Any, v: Any, site: int) -> Any:
    """``obj[i] = v``: an int is I32, or U8 in a bytearray."""
    if type(v) is int:
        if type(obj) is bytearray:
            if 0 <= v <= 255:
                return v
            spec = WIDTHS["U8"]
        elif -2147483648 <= v <= 2147483647:
            return v
        else:
            spec = DEFAULT
    elif _KINDS[type(v)] == _OTHER:
        return v
    else:
        spec = WIDTHS["U8"] if type(obj) is bytearray else DEFAULT
    p = _problem(v, spec)
    if p is not None:
        s = _SITES[site]
        _violate(s.loc, _describe(s, p, type(obj).__name__), p.value)
    return v


# ``obj.attr op= v`` becomes ``obj.attr = check(_iop(obj.attr, v))``: the same in-place
# protocol as the statement (``__iadd__``, falling back to ``__add__``). Python functions rather
# than ``operator.iadd`` & co. so that checked tick code calls no C function outside builtins.
def _iadd(a: Any, b: Any) -> Any:
    a += b
    return a


def _isub(a: Any, b: Any) -> Any:
    a -= b
    return a


def _imul(a: Any, b: Any) -> Any:
    a *= b
    return a


def _ifloordiv(a: Any, b: Any) -> Any:
    a //= b
    return a


def _imod(a: Any, b: Any) -> Any:
    a %= b
    return a


def _ipow(a: Any, b: Any) -> Any:
    a **= b
    return a


def _ilshift(a: Any, b: Any) -> Any:
    a <<= b
    return a


def _irshift(a: Any, b: Any) -> Any:
    a >>= b
    return a


def _iand(a: Any, b: Any) -> Any:
    a &= b
    return a


def _ior(a: Any, b: Any) -> Any:
    a |= b
    return a


def _ixor(a: Any, b: Any) -> Any:
    a ^= b
    return a


# ``/=`` always yields a non-int (a violation); the C function keeps ``/`` out of this file, which
# the static scan of tests/test_tick_integer_only.py reads when the tick reaches it.
_itruediv = operator.itruediv


def _imatmul(a: Any, b: Any) -> Any:
    a @= b
    return a


_AUG_OPS: dict[type[ast.operator], tuple[str, Any]] = {
    ast.Add: ("iadd", _iadd), ast.Sub: ("isub", _isub), ast.Mult: ("imul", _imul),
    ast.FloorDiv: ("ifloordiv", _ifloordiv), ast.Mod: ("imod", _imod), ast.Pow: ("ipow", _ipow),
    ast.LShift: ("ilshift", _ilshift), ast.RShift: ("irshift", _irshift),
    ast.BitAnd: ("iand", _iand), ast.BitOr: ("ior", _ior), ast.BitXor: ("ixor", _ixor),
    ast.Div: ("itruediv", _itruediv), ast.MatMult: ("imatmul", _imatmul),
}

HELPERS: dict[str, Any] = {
    "__fx_op__": _op, "__fx_opu__": _opu, "__fx_st__": _st, "__fx_cast__": _st,
    "__fx_ok__": _ok, "__fx_ret__": _ret,
    "__fx_args__": _args, "__fx_attr__": _attr, "__fx_sub__": _sub,
    **{f"__fx_{name}__": fn for name, fn in _AUG_OPS.values()},
}


# ----------------------------------------------------------------------------- the transformer
_CHECKED_BINOPS: dict[type[ast.operator], str] = {
    ast.Add: "Add", ast.Sub: "Sub", ast.Mult: "Mult", ast.FloorDiv: "FloorDiv", ast.Mod: "Mod",
    ast.Pow: "Pow", ast.LShift: "LShift", ast.RShift: "RShift", ast.BitAnd: "BitAnd",
    ast.BitOr: "BitOr", ast.BitXor: "BitXor", ast.Div: "Div",
}
_CHECKED_UNARY: dict[type[ast.unaryop], str] = {
    ast.USub: "USub", ast.UAdd: "UAdd", ast.Invert: "Invert",
}


def _fold(node: ast.expr) -> int | None:
    """The value of a constant integer expression that is cheap to compute, else None."""
    if isinstance(node, ast.Constant):
        v = node.value
        return v if type(v) is int else None
    if isinstance(node, ast.UnaryOp) and type(node.op) in _CHECKED_UNARY:
        x = _fold(node.operand)
        if x is None:
            return None
        return -x if isinstance(node.op, ast.USub) else ~x if isinstance(node.op, ast.Invert) else x
    if isinstance(node, ast.BinOp) and type(node.op) in _CHECKED_BINOPS:
        a, b = _fold(node.left), _fold(node.right)
        if a is None or b is None or isinstance(node.op, ast.Div):
            return None
        if isinstance(node.op, ast.Pow) and not (0 <= b <= 128 and abs(a) <= 1 << 64):
            return None
        if isinstance(node.op, ast.LShift | ast.RShift) and not 0 <= b <= 256:
            return None
        if isinstance(node.op, ast.FloorDiv | ast.Mod) and b == 0:
            return None
        return int(_PY_OPS[type(node.op)](a, b))
    return None


_PY_OPS: dict[type[ast.operator], Any] = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
    ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod, ast.Pow: operator.pow,
    ast.LShift: operator.lshift, ast.RShift: operator.rshift, ast.BitAnd: operator.and_,
    ast.BitOr: operator.or_, ast.BitXor: operator.xor,
}


_CLOSED_OPS = (ast.BitAnd, ast.BitOr, ast.BitXor, ast.RShift, ast.Mod)


def _known_i64(node: ast.expr) -> bool:
    """An expression whose value is certainly an int inside I64: an in-range int constant, a
    checked operation, or an unchecked one this rule already proved."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
        return node.func.id == "__fx_op__"
    if getattr(node, "_fx_known", False):
        return True
    v = _fold(node)
    return v is not None and I64_LO <= v <= I64_HI


def _is_text(node: ast.expr) -> bool:
    """An operand that makes the result a string/bytes (formatting, concatenation)."""
    return isinstance(node, ast.JoinedStr) or (
        isinstance(node, ast.Constant) and isinstance(node.value, str | bytes)
    )


def _name(id_: str, ctx: ast.expr_context | None = None) -> ast.Name:
    return ast.Name(id=id_, ctx=ctx or ast.Load())


def _call(fn: str, *args: ast.expr) -> ast.Call:
    return ast.Call(func=_name(fn), args=list(args), keywords=[])


def _const(v: object) -> ast.Constant:
    return ast.Constant(value=v)


def _locate(new: ast.AST, src: ast.AST) -> ast.AST:
    """Give every node of ``new`` without a position the position of ``src``."""
    for n in ast.walk(new):
        if "lineno" in n._attributes and not hasattr(n, "lineno"):
            ast.copy_location(n, src)
    return new


def _is_simple_index(sl: ast.expr) -> bool:
    if isinstance(sl, ast.Slice):
        return False
    if isinstance(sl, ast.Tuple):
        return not any(isinstance(e, ast.Slice) for e in sl.elts)
    return True


class _Scope:
    def __init__(self, kind: str, name: str, node: ast.AST | None = None) -> None:
        self.kind = kind  # "module", "class", "function", "lambda", "comp"
        self.name = name  # qualified name
        self.table: dict[str, Spec] = {}
        self.globals: set[str] = set()
        self.nonlocals: set[str] = set()
        self.ret = DEFAULT
        self.temps = 0
        if node is not None and kind == "function":
            self._collect(node)

    def _collect(self, fn: ast.FunctionDef | ast.AsyncFunctionDef) -> None:
        a = fn.args
        for arg in (*a.posonlyargs, *a.args, *a.kwonlyargs):
            self.table[arg.arg] = spec_from_ann(arg.annotation)
        self.ret = spec_from_ann(fn.returns) if fn.returns is not None else DEFAULT
        todo: list[ast.AST] = list(reversed(fn.body))  # depth first, in source order
        while todo:
            n = todo.pop()
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Lambda):
                continue
            if isinstance(n, ast.Global):
                self.globals.update(n.names)
            elif isinstance(n, ast.Nonlocal):
                self.nonlocals.update(n.names)
            elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
                self.table.setdefault(n.target.id, spec_from_ann(n.annotation))
            todo.extend(reversed(list(ast.iter_child_nodes(n))))

    def temp(self) -> str:
        self.temps += 1
        return f"__fx_t{self.temps}__"


class Transformer(ast.NodeTransformer):
    """Rewrites one module's AST (see the module docstring for what is inserted)."""

    def __init__(self, relpath: str) -> None:
        self.relpath = relpath
        self.scopes: list[_Scope] = [_Scope("module", "")]
        self.module_table: dict[str, Spec] = {}
        # qualname of a module-level class -> {attr: Spec} from ``self.attr: T = ...``
        self.class_extra: dict[str, dict[str, Spec]] = {}
        # specialised helpers (parameter checkers) to bind into the module with HELPERS
        self.generated: dict[str, Any] = {}

    # ------------------------------------------------------------------ helpers
    def _loc(self, node: ast.AST) -> str:
        return f"{self.relpath}:{getattr(node, 'lineno', 0)}"

    def _code(self) -> bool:
        """True inside a function or lambda body (module and class bodies are not rewritten)."""
        for s in reversed(self.scopes):
            if s.kind == "comp":
                continue
            return s.kind in ("function", "lambda")
        return False

    def _func(self) -> _Scope:
        for s in reversed(self.scopes):
            if s.kind in ("function", "lambda"):
                return s
        raise AssertionError("no function scope")

    def _name_spec(self, name: str, comp: bool = False) -> tuple[str, Spec]:
        if comp:
            return "comprehension variable", DEFAULT
        fn = self._func()
        if name in fn.globals:
            return "global", self.module_table.get(name, DEFAULT)
        if name in fn.nonlocals:
            for s in reversed(self.scopes[:self.scopes.index(fn)]):
                if s.kind == "function" and name in s.table and name not in s.nonlocals:
                    return "nonlocal", s.table[name]
            return "nonlocal", DEFAULT
        return "local", fn.table.get(name, DEFAULT)

    def _store_check(self, fn: str, value: ast.expr, name: str, src: ast.AST,
                     comp: bool = False, spec: Spec | None = None) -> ast.expr | None:
        kind, sp = self._name_spec(name, comp)
        if spec is not None:
            sp = spec
        if sp.kind == "none":
            return None
        site = _new_site(_Site(self._loc(src), kind, name, sp))
        return _locate(_call(fn, value, _const(site), _const(sp.lo), _const(sp.hi)), src)

    def _store_name(self, target: ast.Name, value: ast.expr, src: ast.AST) -> ast.stmt:
        checked = self._store_check("__fx_st__", value, target.id, src)
        return _locate(ast.Assign(targets=[target], value=checked or value), src)

    def _store(self, target: ast.expr, value: ast.expr, src: ast.AST,
               out: list[ast.stmt]) -> None:
        """Append statements storing ``value`` (an expression evaluated once, first) into
        ``target`` with its check, in the original evaluation order."""
        fn = self._func()
        if isinstance(target, ast.Name):
            out.append(self._store_name(target, value, src))
        elif isinstance(target, ast.Attribute) or (
            isinstance(target, ast.Subscript) and _is_simple_index(target.slice)
        ):
            if not (isinstance(value, ast.Name) and value.id.startswith(HELPER_PREFIX)):
                tv = fn.temp()
                out.append(_locate(ast.Assign(targets=[_name(tv, ast.Store())], value=value),
                                   src))
                value = _name(tv)
            to = fn.temp()
            out.append(_locate(ast.Assign(targets=[_name(to, ast.Store())],
                                          value=target.value), src))
            if isinstance(target, ast.Attribute):
                site = _new_site(_Site(self._loc(src), "attribute", target.attr, DEFAULT))
                check = _call("__fx_attr__", _name(to), _const(target.attr), value,
                              _const(site))
                new_t: ast.expr = ast.Attribute(value=_name(to), attr=target.attr,
                                                ctx=ast.Store())
            else:
                site = _new_site(_Site(self._loc(src), "item", "", DEFAULT))
                check = _call("__fx_sub__", _name(to), value, _const(site))
                new_t = ast.Subscript(value=_name(to), slice=target.slice, ctx=ast.Store())
            out.append(_locate(ast.Assign(targets=[new_t], value=check), src))
        elif isinstance(target, ast.Tuple | ast.List):
            leaves: list[tuple[ast.expr, str]] = []

            def untangle(t: ast.expr) -> ast.expr:
                if isinstance(t, ast.Tuple | ast.List):
                    return type(t)(elts=[untangle(e) for e in t.elts], ctx=ast.Store())
                if isinstance(t, ast.Starred):
                    return ast.Starred(value=untangle(t.value), ctx=ast.Store())
                tmp = fn.temp()
                leaves.append((t, tmp))
                return _name(tmp, ast.Store())

            out.append(_locate(ast.Assign(targets=[untangle(target)], value=value), src))
            for leaf, tmp in leaves:
                self._store(leaf, _name(tmp), src, out)
        else:  # slice assignment, Starred at top level (invalid anyway): unchecked
            out.append(_locate(ast.Assign(targets=[target], value=value), src))

    def _visit_target(self, t: ast.expr) -> None:
        """Rewrite the expressions inside a store target (not the target itself)."""
        if isinstance(t, ast.Attribute):
            t.value = self.visit(t.value)
        elif isinstance(t, ast.Subscript):
            t.value = self.visit(t.value)
            t.slice = self.visit(t.slice)
        elif isinstance(t, ast.Starred):
            self._visit_target(t.value)
        elif isinstance(t, ast.Tuple | ast.List):
            for e in t.elts:
                self._visit_target(e)

    # ------------------------------------------------------------------ scopes
    def visit_Module(self, node: ast.Module) -> ast.Module:
        for st in node.body:
            if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name):
                self.module_table.setdefault(st.target.id, spec_from_ann(st.annotation))
        self._reserved(node)
        self.generic_visit(node)
        return node

    def _reserved(self, tree: ast.AST) -> None:
        for n in ast.walk(tree):
            for ident in (getattr(n, "id", None), getattr(n, "arg", None),
                          getattr(n, "attr", None), getattr(n, "name", None)):
                if isinstance(ident, str) and ident.startswith(HELPER_PREFIX):
                    raise ImportError(f"{self.relpath}:{getattr(n, 'lineno', 0)}: the name "
                                      f"{ident!r} uses the checker's reserved prefix")

    def visit_ClassDef(self, node: ast.ClassDef) -> ast.ClassDef:
        node.decorator_list = [self.visit(d) for d in node.decorator_list]
        node.bases = [self.visit(b) for b in node.bases]
        node.keywords = [self.visit(k) for k in node.keywords]
        outer = self.scopes[-1]
        qual = f"{outer.name}.{node.name}" if outer.name else node.name
        if all(s.kind in ("module", "class") for s in self.scopes):
            extra = self._self_annotations(node)
            if extra:
                self.class_extra[qual] = extra
        self.scopes.append(_Scope("class", qual))
        node.body = self._visit_body(node.body)
        self.scopes.pop()
        return node

    @staticmethod
    def _self_annotations(cls: ast.ClassDef) -> dict[str, Spec]:
        out: dict[str, Spec] = {}
        for fn in cls.body:
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            params = (*fn.args.posonlyargs, *fn.args.args)
            if not params:
                continue
            me = params[0].arg
            for n in ast.walk(fn):
                if (isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Attribute)
                        and isinstance(n.target.value, ast.Name) and n.target.value.id == me):
                    out.setdefault(n.target.attr, spec_from_ann(n.annotation))
        return out

    def _visit_body(self, body: list[ast.stmt]) -> list[ast.stmt]:
        out: list[ast.stmt] = []
        for st in body:
            r = self.visit(st)
            if r is None:
                continue
            out.extend(r if isinstance(r, list) else [r])
        return out

    def _visit_args_defaults(self, a: ast.arguments) -> None:
        a.defaults = [self.visit(d) for d in a.defaults]
        a.kw_defaults = [None if d is None else self.visit(d) for d in a.kw_defaults]

    def _param_check(self, a: ast.arguments, scope: _Scope, src: ast.AST,
                     method: bool) -> ast.Call | None:
        params = [*a.posonlyargs, *a.args, *a.kwonlyargs]
        if method and params and params[0].annotation is None and params[0].arg in (
                "self", "cls"):
            params = params[1:]
        checked = [(p.arg, scope.table.get(p.arg, DEFAULT)) for p in params]
        checked = [(n, s) for n, s in checked if s.kind != "none"]
        if not checked:
            return None
        site = _new_site(_Site(self._loc(src), "parameter", scope.name, DEFAULT,
                               params=tuple(checked)))
        fn = f"__fx_a{site}__"
        self.generated[fn] = _args_checker(site)
        return _locate(_call(fn, *(_name(n) for n, _ in checked)), src)

    def visit_FunctionDef(self, node: ast.FunctionDef | ast.AsyncFunctionDef) -> ast.AST:
        node.decorator_list = [self.visit(d) for d in node.decorator_list]
        self._visit_args_defaults(node.args)
        outer = self.scopes[-1]
        method = outer.kind == "class"
        qual = f"{outer.name}.{node.name}" if outer.name else node.name
        if outer.kind == "function":
            qual = f"{outer.name}.<locals>.{node.name}"
        scope = _Scope("function", qual, node)
        self.scopes.append(scope)
        body = self._visit_body(node.body)
        self.scopes.pop()
        check = self._param_check(node.args, scope, node, method)
        if check is not None:
            doc = (1 if body and isinstance(body[0], ast.Expr)
                   and isinstance(body[0].value, ast.Constant)
                   and isinstance(body[0].value.value, str) else 0)
            body.insert(doc, _locate(ast.Expr(value=check), node))
        node.body = body
        return node

    visit_AsyncFunctionDef = visit_FunctionDef  # type: ignore[assignment]

    def visit_Lambda(self, node: ast.Lambda) -> ast.expr:
        self._visit_args_defaults(node.args)
        outer = self.scopes[-1]
        qual = f"{outer.name}.<lambda>" if outer.name else "<lambda>"
        scope = _Scope("lambda", qual)
        a = node.args
        for arg in (*a.posonlyargs, *a.args, *a.kwonlyargs):
            scope.table[arg.arg] = DEFAULT
        self.scopes.append(scope)
        body = self.visit(node.body)
        self.scopes.pop()
        site = _new_site(_Site(self._loc(node), "return", qual, DEFAULT))
        body = _locate(_call("__fx_ret__", body, _const(site), _const(I32_LO),
                             _const(I32_HI)), node)
        check = self._param_check(a, scope, node, False)
        if check is not None:  # __fx_args__ returns None: ``None or body`` is ``body``
            body = _locate(ast.BoolOp(op=ast.Or(), values=[check, body]), node)
        node.body = body
        return node

    def _visit_comp(self, node: ast.AST, elts: tuple[str, ...]) -> ast.AST:
        code = self._code()
        # the first iterable is evaluated in the enclosing scope
        gens: list[ast.comprehension] = node.generators  # type: ignore[attr-defined]
        gens[0].iter = self.visit(gens[0].iter)
        self.scopes.append(_Scope("comp", self.scopes[-1].name))
        for i, g in enumerate(gens):
            if i:
                g.iter = self.visit(g.iter)
            g.ifs = [self.visit(c) for c in g.ifs]
            if code:
                checks = []
                for leaf in ast.walk(g.target):
                    if isinstance(leaf, ast.Name) and isinstance(leaf.ctx, ast.Store):
                        c = self._store_check("__fx_ok__", _name(leaf.id), leaf.id, g.target,
                                              comp=True)
                        if c is not None:
                            checks.append(c)
                g.ifs[:0] = checks
        for attr in elts:
            setattr(node, attr, self.visit(getattr(node, attr)))
        self.scopes.pop()
        return node

    def visit_ListComp(self, node: ast.ListComp) -> ast.AST:
        return self._visit_comp(node, ("elt",))

    def visit_SetComp(self, node: ast.SetComp) -> ast.AST:
        return self._visit_comp(node, ("elt",))

    def visit_GeneratorExp(self, node: ast.GeneratorExp) -> ast.AST:
        return self._visit_comp(node, ("elt",))

    def visit_DictComp(self, node: ast.DictComp) -> ast.AST:
        return self._visit_comp(node, ("key", "value"))

    # ------------------------------------------------------------------ expressions
    def _is_u64(self, node: ast.expr) -> bool:
        """An unsigned 64-bit operand: a name declared ``U64``, a ``U64(...)`` cast, or an
        operation on one (C's usual arithmetic conversions make the whole operation uint64)."""
        if getattr(node, "_fx_u64", False):
            return True
        return (isinstance(node, ast.Name) and self._code()
                and self._name_spec(node.id)[1].label == "U64")

    def visit_Call(self, node: ast.Call) -> ast.expr:
        """``U64(x)``, ``I16(x)``...: a cast to a declared width. In production the width names
        are ``int`` (``U64(x)`` is ``int(x)``); here ``x`` is checked against the width, and a
        ``U64`` cast makes the operations it takes part in unsigned 64-bit."""
        self.generic_visit(node)
        f = node.func
        if (not self._code() or not isinstance(f, ast.Name) or f.id not in WIDTHS
                or f.id == "int" or len(node.args) != 1 or node.keywords):
            return node
        spec = WIDTHS[f.id]
        site = _new_site(_Site(self._loc(node), "cast", f.id, spec))
        new = _locate(_call("__fx_cast__", node.args[0], _const(site), _const(spec.lo),
                            _const(spec.hi)), node)
        if f.id == "U64":
            new._fx_u64 = True  # type: ignore[attr-defined]
        return new

    def visit_BinOp(self, node: ast.BinOp) -> ast.expr:
        self.generic_visit(node)
        opname = _CHECKED_BINOPS.get(type(node.op))
        if opname is None or not self._code() or _is_text(node.left) or _is_text(node.right):
            return node
        if self._is_u64(node.left) or self._is_u64(node.right):
            site = _new_site(_Site(self._loc(node), "BinOp", opname, DEFAULT))
            new = _locate(_call("__fx_opu__", node, _const(site)), node)
            new._fx_u64 = True  # type: ignore[attr-defined]
            return new
        v = _fold(node)
        if v is not None and I64_LO <= v <= I64_HI:
            return node  # a constant expression in range: the compiler folds it
        if (isinstance(node.op, _CLOSED_OPS) and _known_i64(node.left)
                and _known_i64(node.right)):
            # & | ^ >> % of two ints inside I64 stay inside I64 (or raise, as unchecked code
            # would: negative shift count, zero modulus), so this check could never fire
            node._fx_known = True  # type: ignore[attr-defined]
            return node
        site = _new_site(_Site(self._loc(node), "BinOp", opname, DEFAULT))
        return _locate(_call("__fx_op__", node, _const(site)), node)

    def visit_UnaryOp(self, node: ast.UnaryOp) -> ast.expr:
        self.generic_visit(node)
        opname = _CHECKED_UNARY.get(type(node.op))
        if opname is None or not self._code():
            return node
        v = _fold(node)
        if v is not None and I64_LO <= v <= I64_HI:
            return node  # -1, ~0x0F: constants
        site = _new_site(_Site(self._loc(node), "UnaryOp", opname, DEFAULT))
        return _locate(_call("__fx_op__", node, _const(site)), node)

    def visit_NamedExpr(self, node: ast.NamedExpr) -> ast.expr:
        node.value = self.visit(node.value)
        if self._code():
            checked = self._store_check("__fx_st__", node.value, node.target.id, node)
            if checked is not None:
                node.value = checked
        return node

    # ------------------------------------------------------------------ statements
    def visit_Assign(self, node: ast.Assign) -> ast.AST | list[ast.stmt]:
        node.value = self.visit(node.value)
        for t in node.targets:
            self._visit_target(t)
        if not self._code():
            return node
        if len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            return self._store_name(node.targets[0], node.value, node)
        out: list[ast.stmt] = []
        value = node.value
        if len(node.targets) > 1:
            tv = self._func().temp()
            out.append(_locate(ast.Assign(targets=[_name(tv, ast.Store())], value=value), node))
            value = _name(tv)
        for t in node.targets:
            self._store(t, value, node, out)
        return out

    def visit_AnnAssign(self, node: ast.AnnAssign) -> ast.AST:
        if node.value is None:
            return node
        node.value = self.visit(node.value)
        self._visit_target(node.target)
        if not self._code():
            return node
        spec = spec_from_ann(node.annotation)
        t = node.target
        if isinstance(t, ast.Name):
            checked = self._store_check("__fx_st__", node.value, t.id, node)
        else:  # self.x: I16 = v is checked against its own annotation
            kind = "attribute" if isinstance(t, ast.Attribute) else "item"
            name = t.attr if isinstance(t, ast.Attribute) else ""
            if spec.kind == "none":
                return node
            site = _new_site(_Site(self._loc(node), kind, name, spec))
            checked = _locate(_call("__fx_st__", node.value, _const(site), _const(spec.lo),
                                    _const(spec.hi)), node)
        if checked is not None:
            node.value = checked
        return node

    def visit_AugAssign(self, node: ast.AugAssign) -> ast.AST | list[ast.stmt]:
        node.value = self.visit(node.value)
        self._visit_target(node.target)
        if not self._code():
            return node
        t = node.target
        if isinstance(t, ast.Name):
            post = self._store_check("__fx_st__", _name(t.id), t.id, node)
            if post is None:
                return node
            return [node, _locate(ast.Expr(value=post), node)]
        fn = self._func()
        iop = f"__fx_{_AUG_OPS[type(node.op)][0]}__"
        to = fn.temp()
        out: list[ast.stmt] = [
            _locate(ast.Assign(targets=[_name(to, ast.Store())], value=t.value), node)]
        if isinstance(t, ast.Attribute):
            site = _new_site(_Site(self._loc(node), "attribute", t.attr, DEFAULT))
            cur = ast.Attribute(value=_name(to), attr=t.attr, ctx=ast.Load())
            new = _call("__fx_attr__", _name(to), _const(t.attr),
                        _call(iop, cur, node.value), _const(site))
            dst: ast.expr = ast.Attribute(value=_name(to), attr=t.attr, ctx=ast.Store())
        elif isinstance(t, ast.Subscript) and _is_simple_index(t.slice):
            tk = fn.temp()
            out.append(_locate(ast.Assign(targets=[_name(tk, ast.Store())], value=t.slice),
                               node))
            site = _new_site(_Site(self._loc(node), "item", "", DEFAULT))
            cur = ast.Subscript(value=_name(to), slice=_name(tk), ctx=ast.Load())
            new = _call("__fx_sub__", _name(to), _call(iop, cur, node.value), _const(site))
            dst = ast.Subscript(value=_name(to), slice=_name(tk), ctx=ast.Store())
        else:  # slice target: unchanged
            return node
        out.append(_locate(ast.Assign(targets=[dst], value=new), node))
        return out

    def visit_Return(self, node: ast.Return) -> ast.AST:
        if node.value is None:
            return node
        node.value = self.visit(node.value)
        if not self._code():
            return node
        fn = self._func()
        if fn.ret.kind == "none" or (isinstance(node.value, ast.Constant)
                                     and node.value.value is None):
            return node
        site = _new_site(_Site(self._loc(node), "return", fn.name, fn.ret))
        node.value = _locate(_call("__fx_ret__", node.value, _const(site), _const(fn.ret.lo),
                                   _const(fn.ret.hi)), node)
        return node

    def visit_For(self, node: ast.For | ast.AsyncFor) -> ast.AST:
        node.iter = self.visit(node.iter)
        self._visit_target(node.target)
        node.body = self._visit_body(node.body)
        node.orelse = self._visit_body(node.orelse)
        if not self._code():
            return node
        t = node.target
        pre: list[ast.stmt] = []
        if isinstance(t, ast.Name):
            post = self._store_check("__fx_st__", _name(t.id), t.id, node)
            if post is not None:
                pre.append(_locate(ast.Expr(value=post), node))
        else:
            tmp = self._func().temp()
            node.target = _locate(_name(tmp, ast.Store()), t)  # type: ignore[assignment]
            self._store(t, _name(tmp), node, pre)
        node.body[:0] = pre
        return node

    visit_AsyncFor = visit_For  # type: ignore[assignment]


# ----------------------------------------------------------------------------- marker, paths
_MARKER_RE = re.compile(r"^# fxp: tick[ \t]*$", re.MULTILINE)


def marker_line(source: str, tree: ast.Module | None = None) -> int | None:
    """Line of the ``# fxp: tick`` marker: a whole-line comment before the first top-level
    ``def``/``class`` and outside any statement (so not inside the docstring); else None."""
    matches = list(_MARKER_RE.finditer(source))
    if not matches:
        return None
    if tree is None:
        tree = ast.parse(source)
    first_def = min((min([n.lineno, *(d.lineno for d in n.decorator_list)])
                     for n in tree.body
                     if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)),
                    default=1 << 30)
    spans = [(n.lineno, n.end_lineno or n.lineno) for n in tree.body]
    for m in matches:
        line = source.count("\n", 0, m.start()) + 1
        if line < first_def and not any(a <= line <= b for a, b in spans):
            return line
    return None


def site_path(fullname: str, filename: str) -> str:
    """``filename`` relative to the directory its top-level package was imported from
    (``firmware/common/fixedpoint.py``)."""
    p = os.path.abspath(filename)
    depth = fullname.count(".") + (1 if os.path.basename(p) == "__init__.py" else 0)
    root = os.path.dirname(p)
    for _ in range(depth):
        root = os.path.dirname(root)
    return os.path.relpath(p, root).replace(os.sep, "/")


def transform_source(source: str, filename: str, relpath: str,
                     tree: ast.Module | None = None) -> tuple[ast.Module, Transformer]:
    """Parse (unless ``tree`` is given) and rewrite one module; returns the AST and the
    transformer (whose ``class_extra`` the loader registers after executing the module)."""
    if tree is None:
        tree = ast.parse(source, filename=filename)
    tr = Transformer(relpath)
    tree = tr.visit(tree)
    ast.fix_missing_locations(tree)
    return tree, tr


# ----------------------------------------------------------------------------- the import hook
class CheckedLoader(importlib.machinery.SourceFileLoader):
    """Loads one marked module with its AST rewritten (no ``.pyc`` read or written)."""

    def __init__(self, fullname: str, path: str, source: str, tree: ast.Module) -> None:
        super().__init__(fullname, path)
        self._source = source
        self._tree = tree
        self._extra: dict[str, dict[str, Spec]] = {}
        self._generated: dict[str, Any] = {}

    def get_code(self, fullname: str) -> Any:
        if self._tree is not None:
            source, tree = self._source, self._tree
            self._tree = None  # type: ignore[assignment]
        else:  # importlib.reload: read the file again
            source = importlib.util.decode_source(self.get_data(self.path))
            tree = ast.parse(source, filename=self.path)
        tree, tr = transform_source(source, self.path, site_path(fullname, self.path), tree)
        self._extra = tr.class_extra
        self._generated = tr.generated
        return compile(tree, self.path, "exec", dont_inherit=True)

    def exec_module(self, module: Any) -> None:
        code = self.get_code(module.__name__)
        module.__dict__.update(HELPERS)
        module.__dict__.update(self._generated)
        module.__fx_checked__ = True
        exec(code, module.__dict__)
        for qual, attrs in self._extra.items():
            obj: Any = module
            for part in qual.split("."):
                obj = getattr(obj, part, None)
            if isinstance(obj, type):
                _EXTRA_ANN[obj] = attrs
                _ATTR_SPECS.pop(obj, None)
        # Resolve the attribute declarations of this module's classes now, so that the tick
        # never parses an annotation string (ast.parse is not firmware code).
        for obj in list(vars(module).values()):
            if isinstance(obj, type) and obj.__module__ == module.__name__:
                _prepare_class(obj)


class CheckedFinder(importlib.abc.MetaPathFinder):
    """Finds modules under ``prefixes`` with the normal path machinery and hands the marked ones
    to ``CheckedLoader``; everything else is left to the next finder."""

    def __init__(self, prefixes: tuple[str, ...], exclude: tuple[str, ...]) -> None:
        self.prefixes: tuple[str, ...] = ()
        self.exclude: tuple[str, ...] = ()
        self.add(prefixes, exclude)

    def add(self, prefixes: tuple[str, ...], exclude: tuple[str, ...]) -> None:
        self.prefixes += tuple(p for p in prefixes if p not in self.prefixes)
        self.exclude += tuple(e for e in exclude if e not in self.exclude)

    def wanted(self, fullname: str) -> bool:
        if not fullname.startswith(self.prefixes):
            return False
        return not any(fullname == e or fullname.startswith(e + ".") for e in self.exclude)

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        if not self.wanted(fullname):
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or type(spec.loader) is not importlib.machinery.SourceFileLoader:
            return None
        try:
            source = importlib.util.decode_source(spec.loader.get_data(spec.origin))
        except OSError:
            return None
        if not _MARKER_RE.search(source):
            return None
        tree = ast.parse(source, filename=spec.origin)
        if marker_line(source, tree) is None:
            return None
        spec.loader = CheckedLoader(fullname, spec.origin, source, tree)
        spec.cached = None
        return spec


DEFAULT_EXCLUDE = ("canlayer.checked", "canlayer.intwidth")
DEFAULT_PREFIXES = ("canlayer.", "firmware.")


def install(prefixes: tuple[str, ...] = DEFAULT_PREFIXES,
            exclude: tuple[str, ...] = DEFAULT_EXCLUDE) -> CheckedFinder:
    """Put the checking finder at the front of ``sys.meta_path`` (idempotent: a second call
    adds its prefixes/exclusions to the installed finder). Only modules imported afterwards are
    rewritten, and of those only the ones carrying the ``# fxp: tick`` marker."""
    for f in sys.meta_path:
        if isinstance(f, CheckedFinder):
            f.add(tuple(prefixes), tuple(exclude))
            return f
    f = CheckedFinder(tuple(prefixes), tuple(exclude))
    sys.meta_path.insert(0, f)
    return f


def uninstall() -> None:
    """Remove the finder (modules already rewritten stay rewritten)."""
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, CheckedFinder)]


def is_active() -> bool:
    """True while the checking finder is installed."""
    return any(isinstance(f, CheckedFinder) for f in sys.meta_path)


def is_checked(module: Any) -> bool:
    """True for a module loaded through the checker."""
    return bool(getattr(module, "__fx_checked__", False))
