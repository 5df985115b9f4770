"""Width-checked mode (canlayer/checked.py): the AST rewrite that checks C widths at run time.

Each test writes throwaway modules carrying the ``# fxp: tick`` marker into ``tmp_path``, under a
fresh package name, and imports them through ``install(prefixes=(pkg + ".",))``. The fixture
restores ``sys.meta_path``, ``sys.modules`` and the violation list afterwards (so the tests also
behave in a session that runs with ``HIL_FXP_CHECK=1``).
"""

from __future__ import annotations

import importlib
import importlib.util
import itertools
import json
import os
import subprocess
import sys
import textwrap
import time
import traceback
from pathlib import Path
from types import ModuleType

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canlayer import checked, intwidth
from canlayer.checked import WidthError
from firmware.common.executive import Executive
from firmware.node import error_text

REPO = Path(__file__).resolve().parents[2]
HEADER = (
    '"""Throwaway tick module."""\n'
    "# fxp: tick\n"
    "from __future__ import annotations\n"
    "\n"
    "from canlayer.intwidth import I8, I16, I32, I64, U8, U16, U32, U64\n"
)
I32_MAX = (1 << 31) - 1
I32_MIN = -(1 << 31)
_ids = itertools.count()


class Pkg:
    """A throwaway package on ``sys.path`` whose modules go through the checker."""

    def __init__(self, root: Path) -> None:
        self.name = f"fxchk_{os.getpid()}_{next(_ids)}"
        self.dir = root / self.name
        self.dir.mkdir()
        (self.dir / "__init__.py").write_text("")
        self.sources: dict[str, str] = {}
        checked.install(prefixes=(self.name + ".",))

    def write(self, mod: str, body: str, header: str = HEADER) -> Path:
        src = header + "\n" + textwrap.dedent(body)
        self.sources[mod] = src
        path = self.dir / f"{mod}.py"
        path.write_text(src)
        return path

    def load(self, mod: str, body: str | None = None, header: str = HEADER) -> ModuleType:
        """Import ``pkg.mod`` through the hook (writing it first when ``body`` is given)."""
        if body is not None:
            self.write(mod, body, header)
        importlib.invalidate_caches()
        return importlib.import_module(f"{self.name}.{mod}")

    def load_plain(self, mod: str) -> ModuleType:
        """The same file imported with the normal loader (a name outside the prefix)."""
        name = f"{self.name}_plain_{mod}"
        spec = importlib.util.spec_from_file_location(name, self.dir / f"{mod}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    def line(self, mod: str, text: str) -> int:
        """1-based line of the only line of ``mod`` containing ``text``."""
        hits = [i for i, ln in enumerate(self.sources[mod].splitlines(), 1) if text in ln]
        assert len(hits) == 1, (text, hits)
        return hits[0]

    def site(self, mod: str, text: str) -> str:
        return f"{self.name}/{mod}.py:{self.line(mod, text)}"


@pytest.fixture
def pkg(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    saved_path = list(sys.meta_path)
    saved_finders = {id(f): (f.prefixes, f.exclude) for f in sys.meta_path
                     if isinstance(f, checked.CheckedFinder)}
    saved_violations = checked.violations()
    monkeypatch.syspath_prepend(str(tmp_path))
    checked.reset()
    p = Pkg(tmp_path)
    yield p
    for name in [n for n in sys.modules if n.startswith(p.name)]:
        del sys.modules[name]
    for f in sys.meta_path:
        if id(f) in saved_finders:
            f.prefixes, f.exclude = saved_finders[id(f)]
    sys.meta_path[:] = saved_path
    checked.reset()
    checked._VIOLATIONS.extend(saved_violations)


def raises_width(fn, *args, **kwargs):  # type: ignore[no-untyped-def]
    """Call ``fn`` expecting a WidthError; returns the violation it recorded."""
    before = len(checked.violations())
    with pytest.raises(WidthError) as info:
        fn(*args, **kwargs)
    new = checked.violations()[before:]
    assert len(new) == 1, new
    assert str(info.value) == f"{new[0].site}: {new[0].what}"
    return new[0]


# --------------------------------------------------------------------------- locals
def test_i32_local_overflowing_by_one_is_caught_in_both_directions(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def up(a: int) -> int:
            inc = a + 1
            return inc

        def down(a: int) -> int:
            dec = a - 1
            return dec
        """)
    assert checked.is_checked(m)
    assert m.up(I32_MAX - 1) == I32_MAX and m.down(I32_MIN + 1) == I32_MIN
    assert checked.violations() == []
    v = raises_width(m.up, I32_MAX)
    assert v.site == pkg.site("m", "inc = a + 1")
    assert v.what == "I32 local 'inc' = 2147483648" and v.value == 1 << 31
    v = raises_width(m.down, I32_MIN)
    assert v.site == pkg.site("m", "dec = a - 1")
    assert v.what == "I32 local 'dec' = -2147483649"


def test_annotated_i64_local_holds_2_pow_40_but_a_default_local_does_not(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def wide(a: int) -> I64:
            acc: I64 = a << 40
            return acc

        def narrow(a: int) -> I64:
            acc = a << 40
            return acc
        """)
    assert m.wide(1) == 1 << 40
    assert checked.violations() == []
    v = raises_width(m.narrow, 1)
    assert v.what == f"I32 local 'acc' = {1 << 40}" and v.site == pkg.site("m", "acc = a << 40")


def test_intermediate_beyond_i64_is_caught_even_when_shifted_down(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def mul_shift(a: I64, b: I64) -> int:
            return (a * b) >> 40
        """)
    assert m.mul_shift(1 << 31, 1 << 31) == 1 << 22  # 2**62: fits the accumulator
    # 2**80 >> 40 would fit the return width; the product does not fit the accumulator
    v = raises_width(m.mul_shift, 1 << 40, 1 << 40)
    assert v.what == f"I64 intermediate (BinOp Mult) = {1 << 80}"
    assert v.site == pkg.site("m", "return (a * b) >> 40")
    assert m.mul_shift(-(1 << 62), 2) == -(1 << 23)  # -2**63 fits exactly


def test_i64_edges_of_intermediates(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def mul(a: I64, b: I64) -> I64:
            return a * b

        def neg(a: I64) -> I64:
            return -a
        """)
    assert m.mul(-(1 << 62), 2) == -(1 << 63)  # INT64_MIN fits
    v = raises_width(m.mul, 1 << 62, 2)
    assert v.what == f"I64 intermediate (BinOp Mult) = {1 << 63}"
    v = raises_width(m.neg, -(1 << 63))  # -INT64_MIN does not
    assert v.what == f"I64 intermediate (UnaryOp USub) = {1 << 63}"


# --------------------------------------------------------------------------- floats
def test_float_literal_and_float_attribute_read_are_caught(pkg: Pkg) -> None:
    m = pkg.load("m", """
        class Cfg:
            def __init__(self, values):
                self.values = values

        def half(x: int) -> int:
            return x * 0.5

        def gain(cfg: Cfg) -> int:
            return cfg.values["x"] * 2

        def literal() -> int:
            k = 1.5
            return 0

        def neg_literal() -> int:
            return -0.25
        """)
    v = raises_width(m.half, 3)
    assert v.what == "float operand in BinOp Mult (result 1.5)"
    assert v.site == pkg.site("m", "return x * 0.5")
    assert m.gain(m.Cfg({"x": 3})) == 6
    v = raises_width(m.gain, m.Cfg({"x": 0.75}))
    assert v.what.startswith("float operand in BinOp Mult") and v.value == 1.5
    v = raises_width(m.literal)
    assert v.what == "float in local 'k' = 1.5" and v.site == pkg.site("m", "k = 1.5")
    v = raises_width(m.neg_literal)
    assert v.what.startswith("float operand in UnaryOp USub")


def test_floats_from_dunder_division_and_fromhex(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def used_in_arithmetic(x: int, y: int) -> int:
            return int(x.__truediv__(y) * 1000)

        def stored(x: int, y: int) -> int:
            q = x.__truediv__(y)
            return int(q)

        def converted_at_once(x: int, y: int) -> int:
            return int(x.__truediv__(y))

        def fromhex() -> int:
            return float.fromhex("0x1p3") + 1

        def true_div(x: int, y: int) -> int:
            return x / y
        """)
    v = raises_width(m.used_in_arithmetic, 1, 3)
    assert v.what.startswith("float operand in BinOp Mult")
    v = raises_width(m.stored, 1, 4)
    assert v.what == "float in local 'q' = 0.25"
    v = raises_width(m.fromhex)
    assert v.what == "float operand in BinOp Add (result 9.0)"
    assert v.site == pkg.site("m", 'float.fromhex("0x1p3") + 1')
    v = raises_width(m.true_div, 4, 2)
    assert v.what == "float result of BinOp Div = 2.0"
    # A documented limit: a float that never reaches arithmetic or a store is not seen.
    assert m.converted_at_once(7, 2) == 3
    assert checked.violations()[-1].what == "float result of BinOp Div = 2.0"


def test_other_non_int_numbers_are_caught(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def add(box):
            return box[0] + box[1]

        def store(a):
            x = a
            return 0
        """)
    from decimal import Decimal
    from fractions import Fraction

    assert raises_width(m.add, [Fraction(1, 3), 1]).what.startswith("Fraction operand in BinOp")
    assert raises_width(m.add, [Decimal(1), 1]).what.startswith("Decimal operand in BinOp")
    assert raises_width(m.add, [1j, 1]).what.startswith("complex operand in BinOp")
    assert raises_width(m.store, 2.0).what == "float in parameter 'a' of store() = 2.0"
    assert raises_width(m.store, Fraction(1, 2)).what.startswith("Fraction in parameter 'a'")
    # non-numeric results are not arithmetic
    assert m.add([(1,), (2,)]) == (1, 2) and m.add("ab") == "ab" and m.add([[1], [2]]) == [1, 2]
    assert m.store((1.5, "x")) == 0 and m.store(None) == 0
    assert m.add([True, True]) == 2
    assert len(checked.violations()) == 5


# --------------------------------------------------------------------------- attributes
def test_attribute_stores_are_checked_against_class_annotations(pkg: Pkg) -> None:
    m = pkg.load("m", """
        from dataclasses import dataclass

        @dataclass(slots=True)
        class State:
            narrow: I16 = 0
            flag: bool = False
            hist: tuple[I16, ...] = ()
            pair: tuple[U8, I32] | None = None

        class Child(State):
            pass

        class Plain:
            def __init__(self) -> None:
                self.small: U8 = 0
                self.free = 0

        # values arrive in a one-element list so that only the store is checked
        def put(s, box):
            s.narrow = box[0]

        def bump(s, box):
            s.narrow += box[0]

        def put_flag(s, box):
            s.flag = box[0]

        def put_hist(s, box):
            s.hist = box[0]

        def put_pair(s, box):
            s.pair = box[0]

        def put_small(p, box):
            p.small = box[0]

        def put_free(p, box):
            p.free = box[0]
        """)
    s = m.State()
    m.put(s, [32767])
    v = raises_width(m.put, s, [40000])
    assert v.what == "I16 attribute State.narrow = 40000"
    assert v.site == pkg.site("m", "s.narrow = box[0]")
    assert s.narrow == 32767  # checked before the store
    v = raises_width(m.bump, s, [1])
    assert v.what == "I16 attribute State.narrow = 32768"
    assert v.site == pkg.site("m", "s.narrow += box[0]")
    assert raises_width(m.put, m.Child(), [-32769]).what == "I16 attribute Child.narrow = -32769"
    m.put_flag(s, [True])
    m.put_flag(s, [0])
    assert raises_width(m.put_flag, s, [2]).what == "bool attribute State.flag = 2"
    m.put_hist(s, [(1, -32768, 32767)])
    v = raises_width(m.put_hist, s, [(1, 2, 40000)])
    assert v.what == "I16 attribute State.hist[2] = 40000" and v.value == 40000
    m.put_pair(s, [(255, I32_MAX)])
    m.put_pair(s, [None])
    assert raises_width(m.put_pair, s, [(256, 0)]).what == "U8 attribute State.pair[0] = 256"
    assert raises_width(m.put_pair, s, [(0, 0.5)]).what == "float in attribute State.pair[1] = 0.5"
    p = m.Plain()  # ``self.small: U8 = 0`` in a method declares the attribute
    m.put_small(p, [255])
    assert raises_width(m.put_small, p, [256]).what == "U8 attribute Plain.small = 256"
    m.put_free(p, [I32_MAX])  # undeclared: I32
    m.put_free(p, ["text"])
    m.put_free(p, [[1 << 40]])
    v = raises_width(m.put_free, p, [I32_MAX + 1])
    assert v.what == "I32 attribute Plain.free = 2147483648"
    assert raises_width(m.put_free, p, [0.0]).what == "float in attribute Plain.free = 0.0"


def test_subscript_stores_i32_or_u8_in_a_bytearray(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def put(buf, i, box):
            buf[i] = box[0]

        def add(buf, i, box):
            buf[i] += box[0]
        """)
    lst = [0, 0]
    m.put(lst, 1, [I32_MAX])
    assert raises_width(m.put, lst, 0, [I32_MAX + 1]).what == "I32 item of list = 2147483648"
    ba = bytearray(2)
    m.put(ba, 0, [255])
    assert raises_width(m.put, ba, 1, [256]).what == "U8 item of bytearray = 256"
    assert raises_width(m.add, ba, 0, [1]).what == "U8 item of bytearray = 256"
    d: dict[str, object] = {}
    m.put(d, "k", [(1.5,)])  # not a number: unchecked
    assert raises_width(m.put, d, "k", [1.5]).what == "float in item of dict = 1.5"


# --------------------------------------------------------------------------- boundaries
def test_parameters_and_tuple_returns_are_checked_element_wise(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def pair(a: I64, b: I64) -> tuple[I32, I16]:
            return a, b

        def many(xs: tuple[int, ...]) -> tuple[int, ...]:
            return tuple(x * 2 for x in xs)

        def nothing(x: I64) -> None:
            return x

        def default(x):
            return x
        """)
    assert m.pair(I32_MAX, -32768) == (I32_MAX, -32768)
    v = raises_width(m.pair, 1, 40000)
    assert v.what == "I16 return value of pair()[1] = 40000"
    assert v.site == pkg.site("m", "return a, b")
    assert raises_width(m.pair, 1 << 31, 0).what == "I32 return value of pair()[0] = 2147483648"
    assert raises_width(m.pair, 1 << 63, 0).what == f"I64 parameter 'a' of pair() = {1 << 63}"
    assert m.many((1, 2)) == (2, 4)
    v = raises_width(m.many, (1, 1 << 30))
    assert v.what == f"I32 return value of many()[1] = {1 << 31}"
    v = raises_width(m.many, (1, 1 << 31))
    assert v.what == f"I32 parameter 'xs'[1] of many() = {1 << 31}"
    assert v.site == pkg.site("m", "def many(")
    assert m.nothing(1 << 40) == 1 << 40  # ``-> None``: unchecked
    assert m.default(I32_MIN) == I32_MIN
    assert raises_width(m.default, I32_MIN - 1).what.startswith("I32 parameter 'x' of default()")


def test_unsigned_widths(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def wrap16(x: int) -> U16:
            r: U16 = x
            return r

        def take(u: U16, w: U32, b: U64) -> U64:
            return b
        """)
    assert m.wrap16(0) == 0 and m.wrap16(65535) == 65535
    v = raises_width(m.wrap16, -1)
    assert v.what == "U16 local 'r' = -1" and v.site == pkg.site("m", "r: U16 = x")
    assert raises_width(m.wrap16, 65536).what == "U16 local 'r' = 65536"
    assert m.take(65535, (1 << 32) - 1, (1 << 64) - 1) == (1 << 64) - 1
    assert raises_width(m.take, 0, 1 << 32, 0).what == f"U32 parameter 'w' of take() = {1 << 32}"
    assert raises_width(m.take, 0, 0, -1).what == "U64 parameter 'b' of take() = -1"


def test_loops_unpacking_walrus_comprehensions_globals_nonlocals(pkg: Pkg) -> None:
    m = pkg.load("m", """
        count: U8 = 0
        total = 0

        def loop(xs):
            for x in xs:
                pass
            return 0

        def unpack(t):
            a, (b, *rest) = t
            return 0

        def walrus(x):
            if (y := x * 2) > 0:
                return 1
            return 0

        def comp(xs):
            return [z for z in xs]

        def tick():
            global count
            count += 1
            return count

        def counter(start: I16):
            n: I16 = start
            def step():
                nonlocal n
                n += 1
                return 0
            return step
        """)
    m.loop(range(3))
    assert raises_width(m.loop, [1, 1 << 31]).what == "I32 local 'x' = 2147483648"
    m.unpack((1, (2, 3, 4)))
    assert raises_width(m.unpack, (1, (1 << 31, 3))).what == "I32 local 'b' = 2147483648"
    assert raises_width(m.walrus, 1 << 30).what == "I32 local 'y' = 2147483648"
    assert raises_width(m.comp, [0, 1 << 31]).what == (
        "I32 comprehension variable 'z' = 2147483648")
    m.count = 254
    assert m.tick() == 255
    assert raises_width(m.tick).what == "U8 global 'count' = 256"
    step = m.counter(32766)
    step()
    assert raises_width(step).what == "I16 nonlocal 'n' = 32768"


def test_parameters_named_like_builtins_and_defaults(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def f(type: I16, int: U8 = 0, *rest, K=None, **kw) -> I64:
            return type + int

        def objects(box: list[int], n):
            return n
        """)
    assert m.f(1, 2, 3, 4, K=5, z=6) == 3
    assert raises_width(m.f, 32768).what == "I16 parameter 'type' of f() = 32768"
    assert raises_width(m.f, 0, int=256).what == "U8 parameter 'int' of f() = 256"
    assert raises_width(m.f, 0, K=0.5).what == "float in parameter 'K' of f() = 0.5"
    assert m.objects([1], "text") == "text"
    assert raises_width(m.objects, 1 << 31, 0).what.startswith("I32 parameter 'box'")
    assert raises_width(m.objects, [], 0.5).what == "float in parameter 'n' of objects() = 0.5"


def test_bool_locals(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def f(x) -> bool:
            ok: bool = x
            return ok
        """)
    assert m.f(True) is True and m.f(0) == 0 and m.f(1) == 1
    assert raises_width(m.f, 2).what == "bool local 'ok' = 2"


def test_module_and_class_bodies_are_not_rewritten(pkg: Pkg) -> None:
    m = pkg.load("m", """
        U64_MAX = (1 << 64) - 1
        WIDE = [1 << 70]

        class K:
            LIMIT = 1 << 65

        def at_run_time() -> int:
            return (1 << 64) - 1

        def folded() -> int:
            return 100 * 256 - (1 << 15)
        """)
    assert m.U64_MAX == (1 << 64) - 1 and m.K.LIMIT == 1 << 65
    assert m.folded() == 100 * 256 - (1 << 15)
    assert checked.violations() == []
    assert raises_width(m.at_run_time).what == f"I64 intermediate (BinOp LShift) = {1 << 64}"


# --------------------------------------------------------------------------- the marker
def test_module_without_the_marker_is_not_transformed(pkg: Pkg) -> None:
    body = """
        def up(a):
            inc = a + 1
            return inc * 0.5
        """
    plain = pkg.load("plain", body, header='"""No marker."""\nfrom __future__ import annotations\n')
    in_doc = pkg.load("in_doc", body, header='"""Doc.\n# fxp: tick\n"""\n')
    late = pkg.load("late", textwrap.dedent(body) + "\n# fxp: tick\n", header='"""Doc."""\n')
    indented = pkg.load("indented", body, header='"""Doc."""\n  # fxp: tick\n')
    for mod in (plain, in_doc, late, indented):
        assert not checked.is_checked(mod) and "__fx_op__" not in vars(mod), mod
        assert mod.up(I32_MAX) == (1 << 31) * 0.5
    marked = pkg.load("marked", body, header='"""Doc."""\n# fxp: tick\n')
    assert checked.is_checked(marked)
    raises_width(marked.up, I32_MAX)
    assert checked.marker_line(pkg.sources["marked"]) == 2


def test_reserved_prefix_is_refused(pkg: Pkg) -> None:
    pkg.write("m", """
        def f(__fx_op__):
            return 0
        """)
    with pytest.raises(ImportError, match="reserved prefix"):
        pkg.load("m")


def test_install_is_idempotent_and_uses_the_one_width_table(pkg: Pkg) -> None:
    before = [f for f in sys.meta_path if isinstance(f, checked.CheckedFinder)]
    assert len(before) == 1 and sys.meta_path[0] is before[0]
    again = checked.install(prefixes=(pkg.name + ".",))
    checked.install(prefixes=(pkg.name + ".",))
    assert again is before[0]
    assert [f for f in sys.meta_path if isinstance(f, checked.CheckedFinder)] == before
    assert again.prefixes.count(pkg.name + ".") == 1
    assert checked.is_active()
    assert checked.WIDTH_RANGES is intwidth.WIDTH_RANGES
    assert intwidth.I64 is int and intwidth.U8 is int
    assert checked.ENV_VAR == "HIL_FXP_CHECK"
    m = pkg.load("m", "def f(x):\n    return x + 1\n")
    assert checked.is_checked(m)
    assert importlib.import_module(f"{pkg.name}.m") is m  # not re-imported


def test_record_only_survey_mode(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def f(a: int) -> int:
            b = a * 4
            c = b * 4
            return c

        def g(a: I64) -> I64:
            return (a << 2) >> 2
        """)
    old = checked.set_raising(False)
    try:
        assert m.f(1 << 29) == 1 << 33  # Python's result, every site recorded on the way
        assert m.g(1 << 62) == 1 << 62
    finally:
        checked.set_raising(old)
    assert old is True
    assert [v.what for v in checked.violations()] == [
        f"I32 local 'b' = {1 << 31}", f"I32 local 'c' = {1 << 33}",
        f"I32 return value of f() = {1 << 33}",
        f"I64 intermediate (BinOp LShift) = {1 << 64}"]  # once: no second record per site
    raises_width(m.f, 1 << 29)  # raising again


def test_tracebacks_point_at_the_original_line(pkg: Pkg) -> None:
    m = pkg.load("m", """
        def deep(a: I64) -> I64:
            b = a
            c = b * 1
            return c
        """)
    with pytest.raises(WidthError) as info:
        m.deep(1 << 40)
    frames = [f for f in traceback.extract_tb(info.value.__traceback__)
              if f.filename == str(pkg.dir / "m.py")]
    assert frames and frames[-1].lineno == pkg.line("m", "b = a")
    assert frames[-1].line is not None and frames[-1].line.strip() == "b = a"


def test_the_executive_turns_a_violation_into_the_safe_state(pkg: Pkg) -> None:
    m = pkg.load("m", """
        class App:
            def __init__(self):
                self.safe = 0
                self.x: I16 = 0

            def task_1ms(self, tick: int) -> None:
                self.x = tick * 1000

            def task_10ms(self, tick: int) -> None:
                return None

            def task_100ms(self, tick: int) -> None:
                return None

            def fail_safe(self, tick: int, reason: int) -> None:
                self.safe = reason
        """)
    app = m.App()
    ex = Executive(app, wdg_timeout_ticks=1000)
    for _ in range(40):
        ex.tick()
    assert ex.task_errors == 7 and app.safe == 1  # ticks 33..39 overflow I16
    assert error_text(ex) is not None and error_text(ex).startswith("WidthError: ")
    assert {v.what for v in checked.violations()} >= {"I16 attribute App.x = 33000"}


def test_checker_code_passes_the_tick_purity_checks(pkg: Pkg) -> None:
    """In checked mode the tick runs the checker's helpers: at run time they call only their
    own code and builtins (also on first sight of a new type and for ``op=`` on attributes and
    items), as tests/platform/test_tick_purity.py requires of tick code. (The source scan does
    not apply to the checker: it names float and dunders to classify values, not to compute.)"""
    from test_tick_purity import Trace

    checker = Path(checked.__file__).resolve()
    m = pkg.load("m", """
        from dataclasses import dataclass

        @dataclass(slots=True)
        class S:
            a: I16 = 0
            h: tuple[I16, ...] = ()

        class Fresh:
            pass

        def step(s: S, v: int, buf: list[int]) -> tuple[int, int]:
            s.a += v
            s.h = (v, v)
            buf[0] -= v
            o = Fresh()
            o.k = v
            w = [x * 2 for x in buf]
            return s.a, w[0] >> 1
        """)
    trace = Trace()
    old = sys.getprofile()
    sys.setprofile(trace.hook)
    try:
        got = m.step(m.S(), 3, [1])
    finally:
        sys.setprofile(old)
    assert got == (3, -2)
    files = {Path(f).resolve() for f in trace.files()}
    assert files == {checker, (pkg.dir / "m.py").resolve()}
    calls = {c for c in trace.c_calls if c != ("sys", "setprofile")}
    assert calls and all(mod in (None, "builtins") for mod, _ in calls), calls


# --------------------------------------------------------------------------- same semantics
EQUIV = """
    def mix(a: int, b: int, s: int) -> tuple[int, int]:
        if b == 0:
            return -a, a >> 3
        q, r = a // b, a % b
        acc = 0
        for i in range(s):
            acc += (a >> i) - (b << 1)
            if acc > 1000000:
                break
        t = [x * 2 for x in (q, r, -q) if x]
        if (n := len(t)) == 0:
            return q, ~r

        def inner(z):
            return z ^ (z >> 3) | (z & 5)

        f = lambda y, k=3: -y + k  # noqa: E731
        acc -= inner(r) + f(q)
        acc //= 3
        acc %= 1 << 20
        acc <<= 2
        acc >>= 1
        acc ^= 0x55
        acc |= 1
        acc &= ~2
        acc **= 1
        w = sum(v for v in t) + n
        return acc, +w

    def scan(xs: tuple[int, ...], lim: int) -> int:
        best = lim
        for i, x in enumerate(xs):
            if x < 0:
                continue
            if x > lim:
                return -i
            best = best - x if best > x else x % (lim + 1)
        d = {k: k * k for k in xs[:3]}
        return best + len(d) + (max(xs) if xs else 0) // 2

    class Acc:
        def __init__(self):
            self.v = 0
            self.items = [0, 0, 0]

    def accumulate(a: int, xs: tuple[int, ...]) -> tuple[int, int]:
        st = Acc()
        for j, x in enumerate(xs):
            st.v += x - a
            st.items[j % 3] -= x
            st.items[0], st.v = st.v, st.items[0]
        return st.v, st.items[0] * 2 - st.items[1] + st.items[2]
    """
small = st.integers(-(10**6), 10**6)


@pytest.fixture
def equiv(pkg: Pkg) -> tuple[ModuleType, ModuleType]:
    m = pkg.load("eq", EQUIV)
    plain = pkg.load_plain("eq")
    assert checked.is_checked(m) and not checked.is_checked(plain)
    return m, plain


def outcome(fn, *args):  # type: ignore[no-untyped-def]
    try:
        return ("ok", fn(*args))
    except WidthError:
        raise
    except Exception as exc:  # noqa: BLE001 - the same exception either way
        return ("raised", type(exc))


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(a=small, b=small, s=st.integers(0, 24), xs=st.lists(small, max_size=8))
def test_rewritten_module_computes_the_same_results(equiv, a, b, s, xs) -> None:  # type: ignore[no-untyped-def]
    m, plain = equiv
    xs = tuple(xs)
    assert outcome(m.mix, a, b, s) == outcome(plain.mix, a, b, s)
    assert outcome(m.scan, xs, abs(b)) == outcome(plain.scan, xs, abs(b))
    assert outcome(m.accumulate, a, xs) == outcome(plain.accumulate, a, xs)
    assert checked.violations() == []


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(a=st.integers(I32_MIN, I32_MAX), b=st.integers(I32_MIN, I32_MAX), s=st.integers(0, 40))
def test_rewritten_module_raises_or_agrees_on_any_i32_input(equiv, a, b, s) -> None:  # type: ignore[no-untyped-def]
    m, plain = equiv
    try:
        got = outcome(m.mix, a, b, s)
    except WidthError:
        assert checked.violations()
        return
    assert got == outcome(plain.mix, a, b, s)


ORDER = """
    LOG = []

    class Box:
        def __init__(self):
            self.v = 0
            self.items = [0, 0]

    def get(tag, val):
        LOG.append(tag)
        return val

    def order(box):
        get("obj", box).v = get("val", 5)
        get("obj2", box).items[get("idx", 1)] = get("val2", 7)
        get("obj3", box).v += get("inc", 1)
        get("lst", box.items)[get("i", 0)] += get("inc2", 2)
        a, get("o4", box).v = get("tup", (1, 2))
        p = q = get("chain", 3)
        x = get("t", 1) or get("never", 1)
        y = get("f", 0) and get("never2", 1)
        z = get("c", 4) if get("cond", 0) else get("e", 6)
        lst = [1]
        alias = lst
        lst += [2]
        items = box.items
        get("obj5", box).items += [get("more", 9)]
        return a, p, q, x, y, z, lst is alias, lst, box.v, box.items is items, box.items
    """


def test_evaluation_order_short_circuits_and_in_place_ops_are_kept(pkg: Pkg) -> None:
    m = pkg.load("order", ORDER)
    plain = pkg.load_plain("order")
    got, want = m.order(m.Box()), plain.order(plain.Box())
    assert got == want == (1, 3, 3, 1, 0, 6, True, [1, 2], 2, True, [2, 7, 9])
    assert m.LOG == plain.LOG == ["val", "obj", "val2", "obj2", "idx", "obj3", "inc", "lst",
                                  "i", "inc2", "tup", "o4", "chain", "t", "f", "cond", "e",
                                  "obj5", "more"]


# --------------------------------------------------------------------------- cost
def test_measure_the_slowdown(pkg: Pkg) -> None:
    """Prints the cost of checked mode on a small arithmetic function (nothing is asserted
    about time: the machine is shared)."""
    body = """
        def lowpass(state: I64, x: int, alpha_q15: int) -> I64:
            err = (x << 8) - state
            return state + ((err * alpha_q15 + (1 << 14)) >> 15)
        """
    m = pkg.load("perf", body)
    plain = pkg.load_plain("perf")
    n = 20000

    def run(fn) -> float:  # type: ignore[no-untyped-def]
        best = float("inf")
        for _ in range(3):
            s = 0
            t0 = time.perf_counter()
            for i in range(n):
                s = fn(s, i & 1023, 3000)
            best = min(best, time.perf_counter() - t0)
        return best

    t_plain, t_checked = run(plain.lowpass), run(m.lowpass)
    assert m.lowpass(0, 5, 3000) == plain.lowpass(0, 5, 3000)
    print(f"\nchecked mode: {1e9 * t_plain / n:.0f} ns -> {1e9 * t_checked / n:.0f} ns per call "
          f"(x{t_checked / t_plain:.1f})")


# --------------------------------------------------------------------------- end to end
E2E = """
import json
from canlayer import checked
from firmware.common import fixedpoint as fp
out = {"active": checked.is_active(), "checked": checked.is_checked(fp),
       "mul_q": fp.mul_q(2**31 - 1, 2**31 - 1, 0), "after_mul_q": len(checked.violations())}
for name, args in (("big", (2**70, 1)), ("edge", (2**63 - 1, 1))):
    try:
        out[name] = fp.rshift_round(*args)
    except checked.WidthError as exc:
        out[name] = "WidthError: " + str(exc)
out["violations"] = [[v.site, v.what] for v in checked.violations()]
print(json.dumps(out))
"""


def run_e2e(check: bool) -> dict:
    env = dict(os.environ)
    env.pop(checked.ENV_VAR, None)
    if check:
        env[checked.ENV_VAR] = "1"
    r = subprocess.run([sys.executable, "-c", E2E], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120, check=True)
    return json.loads(r.stdout)


def test_end_to_end_fixedpoint_in_a_checked_subprocess() -> None:
    got = run_e2e(check=True)
    assert got["active"] and got["checked"]
    assert got["mul_q"] == (1 << 31) - 1 and got["after_mul_q"] == 0  # saturated, no violation
    site = "firmware/common/fixedpoint.py"
    assert got["big"] == (f"WidthError: {site}:{_fp_line('def rshift_round')}: "
                          f"I64 parameter 'x' of rshift_round() = {1 << 70}")
    # at the top of I64 the rounding shift cannot overflow: floor plus the first dropped bit
    assert got["edge"] == 1 << 62
    assert len(got["violations"]) == 1


def test_end_to_end_production_mode_is_unchanged() -> None:
    got = run_e2e(check=False)
    assert not got["active"] and not got["checked"]
    assert got["mul_q"] == (1 << 31) - 1
    assert got["big"] == 1 << 69 and got["edge"] == 1 << 62
    assert got["violations"] == []


def _fp_line(text: str) -> int:
    lines = (REPO / "firmware/common/fixedpoint.py").read_text().splitlines()
    hits = [i for i, ln in enumerate(lines, 1) if text in ln]
    assert len(hits) == 1
    return hits[0]


def test_fixedpoint_carries_the_marker() -> None:
    src = (REPO / "firmware/common/fixedpoint.py").read_text()
    assert checked.marker_line(src) is not None
