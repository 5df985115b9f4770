"""Tick-path purity: everything ``Executive.tick()`` reaches is integer-only firmware code.

(a) A real ECU (``make_ecu``) runs a few hundred ticks against the ETB plant emulator with real
E2E-protected frames; a profile hook is active *only* around ``node.executive.tick()`` and
records every Python code object and every C function called there. Every reached source file
must be under ``firmware/`` (no cantools, numpy, ``hil``, calibration or adapter code in the
tick). The run passes through INIT, RUN (control code) and LIMP (sensor frames stop).

(b) Every reached module, and a fixed list of firmware modules even if not reached, is scanned
with ``ast``: no float literal, no true division, no ``float(``/``round(``/``complex(``, no
``**`` with a possibly negative exponent, no import of or attribute access on
math/numpy/time/random/datetime/cmath/decimal/fractions/statistics. No exceptions are allowed.
The scanner itself is checked on snippets that must be flagged.
"""

from __future__ import annotations

import ast
import dataclasses
import gc
import sys
from pathlib import Path
from types import FrameType

import can
import pytest
from ecubench import EcuBench

import canlayer
import firmware
from firmware.common.states import STATE_INIT, STATE_LIMP, STATE_RUN
from firmware.etb.app import DTC_SENSOR_TIMEOUT
from firmware.node import EcuNode
from plant_emulator.etb.model import EtbPlant

FW_DIR = Path(firmware.__file__).resolve().parent
CAN_DIR = Path(canlayer.__file__).resolve().parent
TICK_DIRS = (FW_DIR, CAN_DIR)
STATIC_MODULES = (
    FW_DIR / "common/fixedpoint.py",
    FW_DIR / "common/executive.py",
    FW_DIR / "common/dtc.py",
    FW_DIR / "common/states.py",
    FW_DIR / "etb/app.py",
    FW_DIR / "etb/blocks.py",
    CAN_DIR / "e2e.py",
    CAN_DIR / "com.py",
    CAN_DIR / "codec.py",
)
BANNED_MODULES = frozenset(
    {"math", "cmath", "numpy", "np", "time", "random", "datetime", "decimal", "fractions",
     "statistics"}
)
BANNED_CALLS = frozenset({"float", "round", "complex"})
# dataclass-generated ``__init__`` (DtcRecord built when a DTC latches) has no source file
DATACLASS_INIT = ("<string>", "__create_fn__.<locals>.__init__")


# --------------------------------------------------------------------------- the AST scanner
def scan_source(source: str, name: str = "<snippet>") -> list[str]:
    """Every integer-only violation in ``source`` as ``"name:line: what"``."""
    out: list[str] = []
    for node in ast.walk(ast.parse(source, filename=name)):
        line = getattr(node, "lineno", 0)

        def bad(what: str, line: int = line) -> None:
            out.append(f"{name}:{line}: {what}")

        if isinstance(node, ast.Constant) and isinstance(node.value, float | complex):
            bad(f"float literal {node.value!r}")
        elif isinstance(node, ast.BinOp | ast.AugAssign) and isinstance(node.op, ast.Div):
            bad("true division '/' (use // or a shift)")
        elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
            exp = node.right
            if not (isinstance(exp, ast.Constant) and isinstance(exp.value, int)
                    and exp.value >= 0):
                bad("'**' with a possibly negative exponent")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            if node.func.id in BANNED_CALLS:
                bad(f"call of {node.func.id}()")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in BANNED_MODULES:
                    bad(f"import {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            if node.module and node.module.split(".")[0] in BANNED_MODULES:
                bad(f"from {node.module} import ...")
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if node.value.id in BANNED_MODULES:
                bad(f"attribute access {node.value.id}.{node.attr}")
    return out


def scan_file(path: Path) -> list[str]:
    return scan_source(path.read_text(), str(path.relative_to(FW_DIR.parent)))


def in_tick_dirs(p: Path) -> bool:
    return any(p.is_relative_to(d) for d in TICK_DIRS)


@pytest.mark.parametrize(
    "snippet",
    [
        "x = 1.5",
        "x = 1e3",
        "y = a / b",
        "y /= 2",
        "y = 2 ** -8",
        "y = 2 ** n",
        "y = float(x)",
        "y = round(x)",
        "import math",
        "import numpy as np",
        "import time",
        "from random import random",
        "from decimal import Decimal",
        "import fractions",
        "t = time.monotonic()",
        "y = math.floor(x)",
        "def f(x):\n    return x * 0.5",
    ],
)
def test_scanner_flags_float_constructs(snippet: str) -> None:
    assert scan_source(snippet), snippet


def test_scanner_passes_integer_code() -> None:
    clean = (
        "from __future__ import annotations\n"
        "from firmware.common.fixedpoint import rshift_round\n"
        "def f(a: int, b: int) -> int:\n"
        "    '''Docstrings may say a / b and 0.5.'''\n"
        "    y = a // b + (a >> 3) + 2 ** 8\n"
        "    y //= 2\n"
        "    return rshift_round(y * b, 15)\n"
    )
    assert scan_source(clean) == []


# --------------------------------------------------------------------------- the traced run
class Trace:
    def __init__(self) -> None:
        self.code: set[tuple[str, str]] = set()  # (filename, qualname)
        self.c_calls: set[tuple[str | None, str]] = set()

    def hook(self, frame: FrameType, event: str, arg: object) -> None:
        if event == "call":
            c = frame.f_code
            self.code.add((c.co_filename, c.co_qualname))
        elif event == "c_call":
            self.c_calls.add((getattr(arg, "__module__", None),
                              getattr(arg, "__qualname__", repr(arg))))

    def files(self) -> set[str]:
        return {f for f, q in self.code if (f, q) != DATACLASS_INIT}

    def names(self) -> set[str]:
        return {q for _, q in self.code}


def traced_tick(node: EcuNode, trace: Trace) -> list[can.Message]:
    """``node.tick()`` with the profile hook active only inside ``executive.tick()``."""
    ex = node.executive
    inner = ex.tick

    def tick() -> None:
        # No garbage collection inside the window: gc callbacks (hypothesis registers one that
        # reads time.perf_counter) are not tick code, and the target has no collector.
        gc_on = gc.isenabled()
        gc.disable()
        old = sys.getprofile()
        sys.setprofile(trace.hook)
        try:
            inner()
        finally:
            sys.setprofile(old)
            if gc_on:
                gc.enable()

    ex.tick = tick  # type: ignore[method-assign]
    try:
        return node.tick()
    finally:
        del ex.tick


def assert_integer_state(node: EcuNode) -> None:
    """Every numeric RAM value of the application and its block states is an int."""
    app = node.app
    holders = [app, app.s_tps, app.s_vel_d, app.s_vel_f, app.s_shaper, app.s_pid, app.s_cur]
    for h in holders:
        values = (
            {f.name: getattr(h, f.name) for f in dataclasses.fields(h)}
            if dataclasses.is_dataclass(h)
            else vars(h)
        )
        for k, v in values.items():
            assert not isinstance(v, float | complex), f"{type(h).__name__}.{k} = {v!r}"


@pytest.fixture(scope="module")
def run() -> tuple[Trace, Trace, Trace, EcuNode, list[int]]:
    """INIT/RUN ticks 0..249 (demand steps 20 % -> 60 % -> 35 %), sensors stop at 250."""
    bench = EcuBench()
    node = bench.node
    plant = EtbPlant(seed=3)
    traces = {STATE_INIT: Trace(), STATE_RUN: Trace(), STATE_LIMP: Trace()}
    states: list[int] = []
    duty, enable = 0.0, False
    last_sensor_tick = 249
    for t in range(300):
        plant.step_tick(duty, enable)
        if t <= last_sensor_tick:
            tps1, tps2, i_q10 = plant.sample_sensors()
            bench.sensors(0.0, tps1=tps1, tps2=tps2, current_q10=i_q10)
        bench.demand(20 if t < 80 else 60 if t < 170 else 35)
        if t % 10 == 0:
            bench.aux(plant.vbat_q8_raw())
        before = node.app.ecu_state
        out = traced_tick(node, traces[before])
        states.append(node.app.ecu_state)
        assert_integer_state(node)
        act = bench.act(out)
        enable, duty = bool(act["HBridgeEnable"]), act["Duty"] / 32768
    return traces[STATE_INIT], traces[STATE_RUN], traces[STATE_LIMP], node, states


def test_run_covers_init_run_and_limp(run: tuple[Trace, Trace, Trace, EcuNode, list[int]]) -> None:
    init, run_tr, limp, node, states = run
    assert states[0] == STATE_INIT
    first_run = states.index(STATE_RUN)
    first_limp = states.index(STATE_LIMP)
    assert first_run == 19  # 20 ms of valid frames
    assert first_limp == 249 + 10  # 10 ticks after the last sensor frame (tick 249)
    assert set(states[first_run:first_limp]) == {STATE_RUN}
    assert set(states[first_limp:]) == {STATE_LIMP}
    assert node.app.dtc.is_set(DTC_SENSOR_TIMEOUT)
    assert node.executive.task_errors == 0 and node.executive.wdg_trips == 0
    # the RUN trace covers the whole control chain, the LIMP-entry tick the limp path
    control = {"EtbApp._control", "shaper_step", "velocity_step", "spring_ff", "friction_comp",
               "plate_velocity_step",
               "pid_step", "current_pi_step", "duty_from_voltage", "dual_sensor_step",
               "lowpass_step", "isqrt", "e2e_check", "crc8_profile2", "ComRx.process",
               "EtbApp.task_10ms", "EtbApp.task_100ms",
               # COM transmit is inside the tick too
               "ComTx.run", "ComTx.frames", "ComTx.encode", "AttrBinding.__call__",
               "FrameLayout.pack", "protect"}
    assert control <= run_tr.names(), control - run_tr.names()
    assert {"EtbApp._engage", "shaper_reset", "current_pi_reset"} <= init.names()
    limp_path = {"EtbApp._enter_limp", "EtbApp._outputs_off", "DtcMemory.set", "e2e_reset"}
    assert limp_path <= run_tr.names() | limp.names()
    assert "EtbApp._outputs_off" in limp.names()


def test_tick_reaches_only_firmware_files(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    reached = set().union(*(t.files() for t in run[:3]))
    assert reached, "profile hook saw nothing"
    for f in sorted(reached):
        p = Path(f).resolve()
        assert in_tick_dirs(p), f"tick reached non-firmware code: {f}"
    names = {Path(f).resolve().relative_to(FW_DIR.parent).as_posix() for f in reached}
    assert "firmware/node.py" not in names  # adapter: not part of the tick
    assert "firmware/etb/calibration.py" not in names  # offline, floats allowed
    assert "canlayer/dbc.py" not in names  # offline DBC loading
    expected = {"firmware/common/executive.py", "canlayer/com.py", "canlayer/e2e.py",
                "canlayer/codec.py", "firmware/common/dtc.py", "firmware/common/fixedpoint.py",
                "firmware/common/blocks/pid.py", "firmware/common/blocks/shaper.py",
                "firmware/common/blocks/filters.py", "firmware/etb/app.py",
                "firmware/etb/blocks.py"}
    assert expected <= names, expected - names


def test_tick_calls_no_float_c_functions(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    calls = set().union(*(t.c_calls for t in run[:3]))
    calls.discard(("sys", "setprofile"))
    for module, name in sorted(calls, key=str):
        assert module in (None, "builtins"), f"C call into {module}.{name}"
        assert name not in BANNED_CALLS | {"pow", "divmod", "__truediv__"}, name


def test_reached_and_listed_modules_are_integer_only(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    reached = {Path(f).resolve() for t in run[:3] for f in t.files()}
    listed = set(STATIC_MODULES) | set((FW_DIR / "common/blocks").glob("*.py"))
    for p in listed:
        assert p.is_file(), p
    violations = [v for p in sorted(reached | listed) for v in scan_file(p)]
    assert violations == []


def test_calibration_is_not_scanned_clean() -> None:
    """Sanity: the offline calibration (floats allowed) *is* flagged, so the scan can fail."""
    assert scan_file(FW_DIR / "etb/calibration.py")


def test_trace_sees_foreign_code_in_the_tick() -> None:
    """Sanity: a non-firmware function called from a task shows up in the reached files."""
    node = EcuBench().node
    node.app.task_100ms = lambda tick: Path("x").suffix  # type: ignore[method-assign]
    trace = Trace()
    traced_tick(node, trace)
    foreign = {f for f in trace.files() if not in_tick_dirs(Path(f).resolve())}
    assert str(Path(__file__).resolve()) in {str(Path(f).resolve()) for f in foreign}
    assert any("pathlib" in f for f in foreign)
