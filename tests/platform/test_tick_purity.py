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
import math
import sys
from pathlib import Path
from types import FrameType

import can
import pytest
from ecubench import EcuBench

import canlayer
import firmware
from canlayer import checked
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
    FW_DIR / "common/ecu_app.py",  # the state machine and supervision every target shares
    FW_DIR / "common/isotp.py",  # the UDS channel's ISO-TP transport (receive interrupt, tick)
    FW_DIR / "common/uds.py",  # the UDS server, run in every tick after the tasks
    FW_DIR / "common/seedkey.py",  # the security access's XTEA key check
    FW_DIR / "etb/app.py",
    FW_DIR / "etb/blocks.py",
    FW_DIR / "etb/adapt.py",  # the online friction estimation (issue 8) and its blocks
    FW_DIR / "common/blocks/rls.py",
    FW_DIR / "common/blocks/svf.py",
    CAN_DIR / "e2e.py",
    CAN_DIR / "com.py",
    CAN_DIR / "codec.py",
    CAN_DIR / "secoc.py",  # authenticated frames (SecOC), both ways
)
BANNED_MODULES = frozenset(
    {"math", "cmath", "numpy", "np", "time", "random", "datetime", "decimal", "fractions",
     "statistics"}
)
BANNED_NAMES = frozenset({"float", "round", "complex"})
HSM_CALLS = frozenset({"HASH.copy", "HASH.update", "HASH.digest"})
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
        elif isinstance(node, ast.Name) and node.id in BANNED_NAMES:
            bad(f"use of {node.id}")  # float(x), float.fromhex(s), round(x), complex(...)
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            if node.func.id == "getattr" and any(
                    isinstance(a, ast.Constant) and isinstance(a.value, str)
                    and a.value.startswith("__") for a in node.args[1:2]):
                bad("getattr of a dunder name")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in BANNED_MODULES:
                    bad(f"import {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            if node.module and node.module.split(".")[0] in BANNED_MODULES:
                bad(f"from {node.module} import ...")
        elif isinstance(node, ast.Attribute):
            if node.attr.startswith("__") and node.attr.endswith("__"):
                bad(f"dunder attribute .{node.attr} (x.__truediv__(y) is a '/' in disguise)")
            elif isinstance(node.value, ast.Name) and node.value.id in BANNED_MODULES:
                bad(f"attribute access {node.value.id}.{node.attr}")
    return out


# The width checker: reached only in the checked mode the suite runs in, where the tick calls its
# helpers. It is the verification harness, not firmware: it names float and dunders to classify
# values (never to compute), so the source scan does not apply; the C-call check still does.
CHECKER = CAN_DIR / "checked.py"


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
        # the holes a review found: each passed the scan before
        "y = int(x.__truediv__(y))",
        "y = float.fromhex('0x1p3')",
        "f = float",
        "y = getattr(x, '__truediv__')(y)",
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
        self.c_callers: set[tuple[str, str]] = set()  # (C function, the Python caller)

    def hook(self, frame: FrameType, event: str, arg: object) -> None:
        if event == "call":
            c = frame.f_code
            self.code.add((c.co_filename, c.co_qualname))
        elif event == "c_call":
            name = getattr(arg, "__qualname__", repr(arg))
            self.c_calls.add((getattr(arg, "__module__", None), name))
            self.c_callers.add((name, frame.f_code.co_qualname))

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


@pytest.fixture(scope="module", params=[False, True], ids=["e2e", "secoc"])
def run(request: pytest.FixtureRequest) -> tuple[Trace, Trace, Trace, EcuNode, list[int]]:
    """INIT/RUN ticks 0..249 (demand steps 20 % -> 60 % -> 35 %), sensors stop at 250; on the
    plain bus and on the secured one (SecOC)."""
    bench = EcuBench(secoc=request.param)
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
               "lowpass_step", "isqrt", "e2e_check", "crc16_profile5", "e2e_good", "ComRx.process",
               "EtbApp.task_10ms", "EtbApp.task_100ms",
               # COM transmit is inside the tick too
               "ComTx.run", "ComTx.frames", "ComTx.encode", "AttrBinding.__call__",
               "FrameLayout.pack", "protect"}
    assert control <= run_tr.names(), control - run_tr.names()
    assert {"EtbApp._engage", "shaper_reset", "current_pi_reset"} <= init.names()
    limp_path = {"EcuApp._enter_limp", "EtbApp._outputs_off", "DtcMemory.set", "e2e_reset"}
    assert limp_path <= run_tr.names() | limp.names()
    assert "EtbApp._outputs_off" in limp.names()
    if node.spec.secoc_key_id is not None:  # the secured bus: every frame through SecOC
        secoc = {"secoc_verify", "frame_fv", "secure", "SecOcTx.next_fv", "MacKey.mac"}
        assert secoc <= run_tr.names(), secoc - run_tr.names()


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
                "firmware/etb/blocks.py", "firmware/etb/adapt.py",
                "firmware/common/blocks/rls.py", "firmware/common/blocks/svf.py"}
    assert expected <= names, expected - names


def test_tick_calls_no_float_c_functions(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    calls = set().union(*(t.c_calls for t in run[:3]))
    calls.discard(("sys", "setprofile"))
    # The HSM (canlayer.secoc.MacKey): SHA-256 in C, the MAC a real ECU's crypto hardware
    # computes; reached from MacKey.mac only, and only on the secured bus.
    hsm = {c for c in calls if c[1] in HSM_CALLS}
    secured = run[3].spec.secoc_key_id is not None
    assert hsm == ({(None, n) for n in HSM_CALLS} if secured else set())
    callers = {caller for t in run[:3] for name, caller in t.c_callers if name in HSM_CALLS}
    assert callers <= {"MacKey.mac"}, callers
    for module, name in sorted(calls - hsm, key=str):
        assert module in (None, "builtins"), f"C call into {module}.{name}"
        assert name not in BANNED_NAMES | {"pow", "divmod", "__truediv__", "fromhex"}, name


def test_reached_and_listed_modules_are_integer_only(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    reached = {Path(f).resolve() for t in run[:3] for f in t.files()}
    listed = set(STATIC_MODULES) | set((FW_DIR / "common/blocks").glob("*.py"))
    for p in listed:
        assert p.is_file(), p
    violations = [v for p in sorted((reached | listed) - {CHECKER}) for v in scan_file(p)]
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


# --------------------------------------------------------------------------- closing the holes
def test_every_reached_module_is_width_checked(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    """Every module the tick reaches carries the '# fxp: tick' marker, so the width-checked mode
    (which the suite runs in) rewrote it; and that run found no value outside its width."""
    reached = {Path(f).resolve() for t in run[:3] for f in t.files()}
    unmarked = [str(p) for p in sorted(reached - {CHECKER})
                if checked.marker_line(p.read_text()) is None]
    assert unmarked == []
    assert checked.is_active()
    assert checked.violations() == []


def floats_reachable(root: object, limit: int = 20000) -> list[str]:
    """Paths of every float (or other non-int number) reachable from ``root`` through
    attributes, slots, dataclass fields, dicts, lists and tuples: what tick code can read."""
    seen: set[int] = set()
    out: list[str] = []
    todo: list[tuple[str, object]] = [("node", root)]
    while todo and len(seen) < limit:
        path, obj = todo.pop()
        if isinstance(obj, bool | int | str | bytes | bytearray | type(None)):
            continue
        if isinstance(obj, float | complex):
            out.append(path)
            continue
        if id(obj) in seen or callable(obj) and not hasattr(obj, "__dict__"):
            continue
        seen.add(id(obj))
        if isinstance(obj, dict):
            todo += [(f"{path}[{k!r}]", v) for k, v in obj.items()]
        elif isinstance(obj, list | tuple | set | frozenset) or type(obj).__name__ == "deque":
            todo += [(f"{path}[{i}]", v) for i, v in enumerate(obj)]
        elif isinstance(obj, can.Message):
            continue  # the adapter's frames, not firmware RAM
        else:
            names = list(getattr(obj, "__dict__", {}))
            for cls in type(obj).__mro__:
                names += list(getattr(cls, "__slots__", ()))
            for n in names:
                if hasattr(obj, n) and not n.startswith("__"):
                    todo.append((f"{path}.{n}", getattr(obj, n)))
    return out


def test_no_float_is_reachable_from_the_ecu(
    run: tuple[Trace, Trace, Trace, EcuNode, list[int]],
) -> None:
    """The calibration the tick holds is integer records only (the float values and the PID
    design stay offline), so no float is reachable from the application, COM or executive."""
    node = run[3]
    assert floats_reachable(node.app) == []
    assert floats_reachable(node.rx) == [] and floats_reachable(node.tx) == []
    assert not hasattr(node.cal, "values")


# Each mutation below passed the old purity check; each must now be caught.
def test_mutation_float_calibration_field_is_refused_when_built(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from firmware.etb import calibration

    real = calibration.PidParams

    def float_kp(**kw: object) -> object:
        kw["kp_q16"] = float(kw["kp_q16"])  # type: ignore[arg-type]
        return real(**kw)

    monkeypatch.setattr(calibration, "PidParams", float_kp)
    with pytest.raises(calibration.CalibrationError, match=r"pid.kp_q16 must be an int"):
        calibration.build_calibration()


def test_mutation_float_record_in_the_tick_is_caught(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    bench = EcuBench()
    bench.to_run()
    node = bench.node
    cal = node.cal
    bad = dataclasses.replace(cal, pid=dataclasses.replace(cal.pid, kp_q16=1486.0))
    assert floats_reachable(bad) == ["node.pid.kp_q16"]
    monkeypatch.setattr(node.app, "cal", bad)
    checked.reset()
    bench.step()
    assert any("float" in v.what for v in checked.violations()), checked.violations()
    assert node.app.ecu_state == STATE_LIMP  # the WidthError ended in the safe state
    checked.reset()


def test_mutation_reading_a_float_dict_from_the_tick_is_caught(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    bench = EcuBench()
    bench.to_run()
    app = bench.node.app
    values = {"ff_spring_k_a_pct": 0.003568}
    app.cal_values = values  # what EtbCal.values used to be
    assert floats_reachable(app) == ["node.cal_values['ff_spring_k_a_pct']"]
    # and a tick that uses it is a checked-mode violation
    real = app._control

    def control_reading_floats() -> None:
        real()
        app.i_ff_a_q10 = app.i_ff_a_q10 + values["ff_spring_k_a_pct"] * 1024

    monkeypatch.setattr(app, "_control", control_reading_floats)
    checked.reset()
    bench.step()
    assert any("float" in v.what for v in checked.violations())
    checked.reset()


@pytest.mark.parametrize("line", [
    "        y = int(x.__truediv__(3))",
    "        y = int(float.fromhex('0x1p3'))",
])
def test_mutations_dunder_and_float_method_calls_are_refused(line: str) -> None:
    """Inserted into a real tick function, the source scan flags them."""
    src = (FW_DIR / "common/blocks/pid.py").read_text()
    anchor = "    up = mul_q(p.kp_q16, e_q8, 14)\n"
    assert anchor in src
    mutated = src.replace(anchor, "    if e_q8:\n        x = e_q8\n" + line + "\n" + anchor)
    assert scan_source(src) == []
    assert scan_source(mutated)


# --------------------------------------------------------------------------- the winch ECU
# "predict": the MPC with the heave prediction feeding its preview, the predictor's window
# shrunk (16 samples 100 ms apart, the first transform after 0.4 s) so that it runs its FFT,
# its peak search, its estimator and its table within the run
WINCH_RUNS = {
    "pid": ({"winch_controller": "pid"}, 300),
    "mpc": ({"winch_controller": "mpc"}, 300),
    "predict": ({"winch_controller": "mpc", "mpc_preview": "predict", "predict_fft_points": 16,
                 "predict_fft_spacing_ms": 100, "predict_min_window_s": 0.4}, 1500),
}


@pytest.fixture(scope="module", params=list(WINCH_RUNS))
def winch_run(request: pytest.FixtureRequest) -> tuple[Trace, list[int], str]:
    """The winch ECU through INIT, RUN (PID or MPC, corrections, dither on a moving heave) and
    LIMP (encoder frames stop 50 ticks before the end), against a rough integrator of its valve
    voltage."""
    from ecubench import WinchEcuBench

    sets, ticks = WINCH_RUNS[request.param]
    bench = WinchEcuBench(sets)
    trace = Trace()
    states: list[int] = []
    count, volts = 0, 5.745
    for t in range(ticks):
        if volts > 7.12:  # a crude valve: reel in above the band, out below it
            count += round((volts - 7.12) * 7)
        elif volts < 4.37:
            count -= round((4.37 - volts) * 7)
        if t < ticks - 50:
            bench.bus.send("WINCH_ENCODER", EncoderCount=count)
        if t % 10 == 0:
            bench.bus.send("WINCH_HEAVE", HeavePosition=round(400 * math.sin(t / 40)))
            bench.bus.send("WINCH_AUX", LineTension=1000, PumpPressure=20 * 64)
        out = traced_tick(bench.node, trace)
        volts = bench.valve_v(out)
        states.append(bench.app.ecu_state)
    return trace, states, request.param


def test_winch_tick_is_firmware_only_and_integer_only(
        winch_run: tuple[Trace, list[int], str]) -> None:
    trace, states, controller = winch_run
    assert {STATE_INIT, STATE_RUN, STATE_LIMP} <= set(states)
    for f in sorted(trace.files()):
        assert in_tick_dirs(Path(f).resolve()), f"tick reached non-firmware code: {f}"
    control = {"winch_pid_step"} if controller == "pid" else {
        "WinchApp._mpc_u_q16", "delay_ahead", "rate_box", "fgm_warm_start", "fgm_solve"}
    if controller == "predict":
        control |= {"predict_update", "predict_tick", "predict_heave", "fft_load", "fft_stage",
                    "fft_peaks", "_finish_transform", "_fill_table", "_rls_update_n", "sin_q15"}
    assert control | {"gain_correct", "deadband_correct", "dither_step", "delay_sp",
                      "delay_push", "encoder_rev_q16", "WinchApp._control", "EcuApp._state_step",
                      "EcuApp._supervise_rx", "WinchApp._outputs_off"} <= trace.names()
    for module, name in trace.c_calls - {("sys", "setprofile")}:
        assert module in (None, "builtins"), f"C call into {module}.{name}"
        assert name not in BANNED_NAMES | {"pow", "divmod", "__truediv__", "fromhex"}, name
    reached = {Path(f).resolve() for f in trace.files()}
    listed = {FW_DIR / "winch/app.py", FW_DIR / "winch/blocks.py"}
    if controller == "predict":
        listed |= {FW_DIR / "winch/predict.py", FW_DIR / "common/blocks/fft.py"}
    assert listed <= reached
    assert [v for p in sorted(reached - {CHECKER}) for v in scan_file(p)] == []
