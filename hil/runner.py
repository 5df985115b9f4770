"""``hil run``: validate a scenario, start the plant and the ECU, collect the results.

Processes. With the ``unix`` or ``socketcan`` transport the ECU and the plant are separate OS
processes (``python -m hil.child``), each with its own python-can bus; the ``virtual`` transport
runs both in this process (two threads, python-can's in-process bus). Children are started with
``PR_SET_PDEATHSIG`` so they die with the runner even if it is killed with SIGKILL; on Ctrl-C or
SIGTERM the runner forwards SIGTERM, waits for the children to write their results and the
frame log, and only then exits.

Everything a user can get wrong (profile, CSV, DBC, transport, ``--set``, ``--fault``) is checked
before any process starts, and reported as one line.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can
import numpy as np

from firmware.ecu_node import make_ecu
from firmware.etb.calibration import CalibrationError, build_calibration, resolve
from hil.busload import bus_load_from_dbc, bus_load_from_frames
from hil.drivers import run_ecu_lockstep, run_ecu_realtime, run_plant
from hil.faults import Fault, FaultError, ecu_stop_tick, parse_fault
from hil.framelog import FrameLog
from hil.frames import DbcError, EtbFrames
from hil.metrics import compute_metrics
from hil.plot import plot_run
from hil.profiles import PROFILES, ProfileError, load_profile_csv, make_profile
from hil.transport import TransportError, resolve_transport
from plant_emulator.bound import time_optimal_step
from plant_emulator.etb_model import EtbPlant
from plant_emulator.node import PlantNode

COMPENSATION_MODES = {"off": 0, "coulomb": 1, "stribeck": 2}
MODES = ("lockstep", "realtime")
CHILD_READY_TIMEOUT_S = 30.0
CHILD_STOP_TIMEOUT_S = 10.0


class RunError(Exception):
    """A user-facing failure: printed as one ``error:`` line, exit status 2."""


@dataclass
class RunConfig:
    target: str = "etb"
    profile: str | None = "step"
    profile_csv: str | None = None
    duration_s: float = 2.0
    mode: str = "lockstep"
    transport: str = "auto"
    channel: str | None = None
    seed: int = 0
    compensation: str = "stribeck"
    sets: dict[str, float] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)
    out: str = "out/run"
    interface: str = ""  # resolved python-can interface
    plot: bool = True

    def save(self, rundir: Path) -> None:
        (rundir / "run_config.json").write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, rundir: Path) -> RunConfig:
        return cls(**json.loads((rundir / "run_config.json").read_text()))

    @property
    def lockstep(self) -> bool:
        return self.mode == "lockstep"

    def calibration_overrides(self) -> dict[str, float]:
        ov = dict(self.sets)
        ov.setdefault("friction_mode", float(COMPENSATION_MODES[self.compensation]))
        return ov

    def parsed_faults(self) -> list[Fault]:
        return [parse_fault(f) for f in self.faults]


def parse_sets(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise RunError(f"bad --set {item!r}: expected NAME=VALUE")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise RunError(f"bad --set {item!r}: {value!r} is not a number") from None
    return out


def validate(cfg: RunConfig) -> tuple[np.ndarray, EtbFrames]:
    """Check everything before a process starts; returns the setpoints and the frame codecs."""
    if cfg.target != "etb":
        raise RunError(f"unknown target {cfg.target!r} (available: etb)")
    if cfg.mode not in MODES:
        raise RunError(f"unknown mode {cfg.mode!r} (choose from {', '.join(MODES)})")
    if cfg.compensation not in COMPENSATION_MODES:
        raise RunError(f"unknown compensation {cfg.compensation!r} "
                       f"(choose from {', '.join(COMPENSATION_MODES)})")
    if not (cfg.duration_s > 0) or cfg.duration_s > 24 * 3600:
        raise RunError(f"bad --duration {cfg.duration_s!r}: seconds > 0 expected")
    try:
        if cfg.profile_csv:
            setpoints = load_profile_csv(cfg.profile_csv, cfg.duration_s)
        else:
            if cfg.profile not in PROFILES:
                raise RunError(f"unknown profile {cfg.profile!r} "
                               f"(choose from {', '.join(PROFILES)} or use --profile-csv)")
            setpoints = make_profile(cfg.profile, cfg.duration_s, cfg.seed)
        build_calibration(cfg.calibration_overrides())  # the full build: derived values too
        cfg.parsed_faults()
        frames = EtbFrames()
        interface, channel = resolve_transport(cfg.transport, cfg.channel)
    except (ProfileError, CalibrationError, FaultError, DbcError, TransportError) as exc:
        raise RunError(str(exc)) from None
    cfg.interface, cfg.channel = interface, channel
    return setpoints, frames


# ---------------------------------------------------------------------------- node bodies
def run_ecu_node(cfg: RunConfig, bus: can.BusABC, stop: threading.Event,
                 ready: Callable[[], None] | None = None) -> dict:
    frames = EtbFrames()
    ecu = make_ecu(frames, cfg.calibration_overrides(), ecu_stop_tick(cfg.parsed_faults()))
    if ready is not None:
        ready()  # only once the firmware is built: a start-up failure is seen as one
    if cfg.lockstep:
        st = run_ecu_lockstep(ecu, bus, stop)
    else:
        st = run_ecu_realtime(ecu, bus, stop)
    report = {"ecu": ecu.report(), "loop": st.summary()}
    _write_json(Path(cfg.out) / "ecu_report.json", report)
    return report


def run_plant_node(cfg: RunConfig, bus: can.BusABC, stop: threading.Event,
                   setpoints: np.ndarray, progress: bool = False) -> dict:
    frames = EtbFrames()
    rundir = Path(cfg.out)
    plant = EtbPlant(seed=cfg.seed)
    node = PlantNode(frames, plant, setpoints, cfg.parsed_faults(), cfg.lockstep)
    log = FrameLog(rundir / "frames.log", cfg.channel or "hil0", cfg.lockstep)
    t0 = time.monotonic()

    def show(k: int, n: int) -> None:
        if progress:
            print(f"  {k / 1000:7.2f} / {n / 1000:.2f} s simulated, "
                  f"{time.monotonic() - t0:6.1f} s wall", file=sys.stderr, flush=True)

    try:
        st = run_plant(node, bus, log, cfg.lockstep, stop, show)
    finally:
        log.close()
        np.savez(rundir / "trace.npz", **node.truncated_trace())
    busload = bus_load_from_frames(log.timestamps, log.dlcs) if log.timestamps else None
    report = {"plant": node.report(), "loop": st.summary(), "frames_logged": log.count,
              "bus_load_measured": busload, "interrupted": stop.is_set()}
    _write_json(rundir / "plant_report.json", report)
    return report


def _write_json(path: Path, obj: object) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)  # never a half-written report


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(repr(o))


# ---------------------------------------------------------------------------- processes
def _pdeathsig() -> None:
    """Child pre-exec: get SIGTERM when the parent dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)
    except OSError:
        pass


class Children:
    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, role: str, rundir: Path) -> subprocess.Popen[str]:
        p = subprocess.Popen(
            [sys.executable, "-m", "hil.child", role, str(rundir)],
            stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
            preexec_fn=_pdeathsig,
        )
        self.procs[role] = p
        return p

    def terminate_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + CHILD_STOP_TIMEOUT_S
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _wait_ready(p: subprocess.Popen[str], role: str) -> None:
    assert p.stdout is not None
    t_end = time.monotonic() + CHILD_READY_TIMEOUT_S
    line = ""
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if line.strip() == "READY" or line == "":
            break
    if line.strip() != "READY":
        raise RunError(f"{role} process failed to start (exit status {p.poll()})")


def _run_processes(cfg: RunConfig, rundir: Path, stop: threading.Event) -> None:
    kids = Children()
    try:
        ecu = kids.start("ecu", rundir)
        _wait_ready(ecu, "ecu")
        plant = kids.start("plant", rundir)
        stops_itself = ecu_stop_tick(cfg.parsed_faults()) is not None
        while plant.poll() is None:
            if stop.is_set():
                break
            if ecu.poll() is not None and (ecu.returncode != 0 or not stops_itself):
                raise RunError(f"ecu process ended during the run (exit status {ecu.returncode})")
            time.sleep(0.05)
        if stop.is_set():
            return
        if plant.returncode != 0:
            raise RunError(f"plant process failed (exit status {plant.returncode})")
    finally:
        kids.terminate_all()


def _run_threads(cfg: RunConfig, setpoints: np.ndarray, stop: threading.Event) -> None:
    ecu_bus = can.Bus(interface="virtual", channel=cfg.channel, receive_own_messages=False)
    plant_bus = can.Bus(interface="virtual", channel=cfg.channel, receive_own_messages=False)
    ecu_stop = threading.Event()
    errors: list[BaseException] = []

    def ecu_body() -> None:
        try:
            run_ecu_node(cfg, ecu_bus, ecu_stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)

    th = threading.Thread(target=ecu_body, name="ecu", daemon=True)
    th.start()
    try:
        run_plant_node(cfg, plant_bus, stop, setpoints, progress=True)
    finally:
        ecu_stop.set()
        th.join(timeout=CHILD_STOP_TIMEOUT_S)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    if errors:
        raise errors[0]


def run(cfg: RunConfig) -> dict:
    setpoints, frames = validate(cfg)
    rundir = Path(cfg.out)
    try:
        rundir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot create output directory {rundir}: {exc.strerror}") from None
    for stale in ("metrics.json", "ecu_report.json", "plant_report.json", "trace.npz"):
        (rundir / stale).unlink(missing_ok=True)
    cfg.save(rundir)
    np.save(rundir / "setpoints.npy", setpoints)
    stop = threading.Event()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):  # type: ignore[no-untyped-def]
        stop.set()

    for s in previous:
        signal.signal(s, on_signal)
    try:
        if cfg.interface == "virtual":
            _run_threads(cfg, setpoints, stop)
        else:
            _run_processes(cfg, rundir, stop)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    metrics = assemble_metrics(cfg, frames, rundir)
    metrics["interrupted"] = stop.is_set()
    _write_json(rundir / "metrics.json", metrics)
    if cfg.plot:
        _plot(cfg, rundir)
    return metrics


# ---------------------------------------------------------------------------- results
def load_trace(rundir: Path) -> dict[str, np.ndarray]:
    with np.load(rundir / "trace.npz") as z:
        return {k: z[k] for k in z.files}


def _read_json(path: Path) -> dict:
    if not path.exists():
        raise RunError(f"{path.name} missing: the {path.stem.split('_')[0]} process did not finish")
    return json.loads(path.read_text())


def assemble_metrics(cfg: RunConfig, frames: EtbFrames, rundir: Path) -> dict:
    tr = load_trace(rundir)
    ecu = _read_json(rundir / "ecu_report.json")
    plant = _read_json(rundir / "plant_report.json")
    run_mask = tr["ecu_state"] == 1
    m = compute_metrics(tr["t_ms"], tr["setpoint_pct"], tr["pos_pct"], run_mask)
    bound = None
    if m.get("step_from_pct") is not None and m.get("step_to_pct") is not None:
        duty_max = resolve(cfg.calibration_overrides())["duty_max"]
        b = time_optimal_step(from_pct=m["step_from_pct"], to_pct=m["step_to_pct"],
                              duty_limit=duty_max)
        bound = b["rise_time_ms"]
    e, eloop, ploop = ecu["ecu"], ecu["loop"], plant["loop"]
    sim_s = plant["plant"]["ticks"] / 1000.0
    measured = plant.get("bus_load_measured") or {}
    dbc_load = bus_load_from_dbc(frames.db, lockstep=cfg.lockstep)
    out = {
        **m,
        "rise_time_bound_ms": bound,
        "rise_time_ratio": (m["rise_time_ms"] / bound) if bound and m.get("rise_time_ms") else None,
        "deadline_misses": eloop.get("deadline_misses", 0) + ploop.get("deadline_misses", 0),
        "deadline_misses_ecu": eloop.get("deadline_misses", 0),
        "deadline_misses_plant": ploop.get("deadline_misses", 0),
        "period_jitter_p50_us": eloop.get("period_jitter_p50_us"),
        "period_jitter_p99_us": eloop.get("period_jitter_p99_us"),
        "period_jitter_max_us": eloop.get("period_jitter_max_us"),
        "plant_period_jitter_p99_us": ploop.get("period_jitter_p99_us"),
        "realtime_factor": sim_s / ploop["wall_s"] if ploop.get("wall_s") else None,
        "task_1ms_median_us": eloop.get("task_1ms_median_us"),
        "task_1ms_p99_us": eloop.get("task_1ms_p99_us"),
        "loop_median_us": eloop.get("loop_median_us"),
        "bus_load_pct": measured.get("max_pct", dbc_load["total_pct"]),
        "bus_load_dbc_pct": dbc_load["total_pct"],
        "frames_rejected": e["rejected_crc"] + e["rejected_counter"],
        "frames_rejected_crc": e["rejected_crc"],
        "frames_rejected_counter": e["rejected_counter"],
        "frames_rejected_by_plant": plant["plant"]["actuation_rejected_crc"]
        + plant["plant"]["actuation_rejected_counter"],
        "rx_timeouts": e["rx_timeouts"],
        "final_state": e["final_state"],
        "dtcs": e["dtcs"],
        "limp_entered_ms": e["limp_entered_ms"],
        "ecu_stopped_at_ms": ploop.get("ecu_silent_at_tick"),
        "frames_logged": plant["frames_logged"],
        "simulated_s": sim_s,
        "mode": cfg.mode,
        "transport": cfg.interface,
        "channel": cfg.channel,
        "seed": cfg.seed,
        "compensation": cfg.compensation,
    }
    return out


def _plot(cfg: RunConfig, rundir: Path) -> None:
    tr = load_trace(rundir)
    title = (f"ETB {cfg.profile_csv or cfg.profile}, {cfg.mode}, {cfg.interface}, "
             f"compensation {cfg.compensation}, seed {cfg.seed}")
    plot_run(tr, rundir / "plot.png", title)
