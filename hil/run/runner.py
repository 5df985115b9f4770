"""``hil run``: validate a scenario, start the plant and the ECU together, watch them, collect
the results, and report every failure as one.

The ``virtual`` transport runs both nodes in this process on python-can's in-process bus (in
lockstep in this thread, the plant giving the ECU a turn whenever it waits for it; in realtime
as two threads); ``unix`` and ``socketcan`` start them as child processes (``hil.run.processes``).
Both nodes are built and ready before the run starts, and start at one common time. The runner
stops the run with an error when the plant makes no progress for ``STALL_S`` (a stopped or stuck
plant), when a node ends early or fails, or at the scenario's overall deadline; a run interrupted by
Ctrl-C or SIGTERM stops the nodes, waits for their results and the frame log, and says so. In
every case the partial results are written (``metrics.json`` carries ``error``).

A lockstep run whose receivers show evidence of a second sender on the bus (E2E conflicts or
resynchronisations the bench's own frames do not explain, a second sync for a tick already run:
``hil.run.results.second_sender_frames``) has failed too, even if both nodes ended well: a foreign
frame may have been used, so its trace is not the scenario's.

Exit statuses of ``hil run``: 0 done, 1 the run failed (:class:`RunFailed`), 2 bad input
(:class:`RunError`), 130 interrupted (:class:`RunInterrupted`).
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import can

from canlayer.transport import TransportError
from canlayer.transport.virtual import VirtualBus
from hil.errors import RunError, RunFailed, RunInterrupted
from hil.run.config import RunConfig, n_ticks, validate
from hil.run.nodes import (
    ECU_REPORT,
    PLANT_REPORT,
    TRACE_PARTS,
    EcuSession,
    progress_printer,
    run_ecu_node,
    run_plant_node,
    write_json,
)
from hil.run.processes import ChildError, Children
from hil.run.results import (
    assemble_metrics,
    load_trace,
    read_report,
    second_sender_error,
    second_sender_frames,
    write_plot,
    write_timing_plot,
)
from hil.run.rt import fallback_note
from hil.targets import Target
from plant_emulator.faults import ecu_stop_tick

STALL_S = 3.0  # no plant heartbeat for this long: the plant is stopped or stuck
START_DELAY_S = 0.1  # between GO and the common start time (both children are waiting)
STALE_RESULTS = ("metrics.json", ECU_REPORT, PLANT_REPORT, "trace.npz", "frames.log",
                 "plot.png", "timing.png", "bus.dbc", "run_config.json")
THREADS_NOTE = ("real-time means unavailable, running without them: the virtual transport runs "
                "both nodes as threads of this process (--transport unix or socketcan runs them "
                "as processes, with the means)")

__all__ = ["RunConfig", "RunError", "RunFailed", "RunInterrupted", "load_trace", "run"]



def overall_deadline_s(cfg: RunConfig) -> float:
    """A backstop, beyond the stall detection: a lockstep run slower than 1/100 of real time,
    or a realtime run 50 % over its length, is broken."""
    if cfg.lockstep:
        return 60.0 + 100.0 * cfg.duration_s
    return 30.0 + 1.5 * cfg.duration_s


def _run_processes(cfg: RunConfig, target: Target, rundir: Path,
                   stop: threading.Event, announce: bool = False) -> str | None:
    """Run the two children; returns the reason the run failed (None: it completed).
    ``announce``: one ``note:`` line on stderr for the real-time means a child could not have."""
    stops_itself = ecu_stop_tick(cfg.parsed_faults(target)) is not None
    return run_children(cfg, {"ecu": rundir}, ("plant", rundir), stop, stops_itself, announce)


def run_children(cfg: RunConfig, ecus: dict[str, Path], plant_role: tuple[str, Path],
                 stop: threading.Event, stops_itself: bool, announce: bool = False) -> str | None:
    """Run the ECU children (``{name: rundir}``, each ``node_process ecu RUNDIR``) and the
    plant child (``(role, rundir)``) of a run; returns the reason the run failed (None: it
    completed). ``stops_itself``: an ECU's planned stop (``ecu-stop``) ends it early."""
    kids = Children()
    n = n_ticks(cfg)
    try:
        ecu_procs = {name: kids.start("ecu", d, name) for name, d in ecus.items()}
        plant = kids.start(plant_role[0], plant_role[1], "plant")
        if not (all(kids.wait_ready(name, stop) for name in ecus)
                and kids.wait_ready("plant", stop)):
            return None  # interrupted during start-up
        note = fallback_note(kids.rt_means) if cfg.rt_wanted else None
        if announce and note:
            print(f"note: {note}", file=sys.stderr, flush=True)
        kids.go(time.monotonic_ns() + int(START_DELAY_S * 1e9))
        t_end = time.monotonic() + overall_deadline_s(cfg)
        while plant.poll() is None:
            if stop.is_set():
                return None
            kids.heartbeat("plant", 0.05)
            for name, ecu in ecu_procs.items():
                if ecu.poll() is not None and ecu.returncode != 0:
                    return (_report_error(ecus[name] / ECU_REPORT)
                            or f"{name} process ended during the run (exit status "
                               f"{ecu.returncode})")
            now = time.monotonic()
            if now - kids.last_beat > STALL_S:
                return (f"the plant made no progress for {STALL_S:g} s (at tick "
                        f"{max(kids.last_tick, 0)} of {n}): stopped or stuck")
            if now > t_end:
                return f"the run exceeded its overall deadline of {overall_deadline_s(cfg):g} s"
        if plant.returncode not in (0, 1):
            return f"plant process failed (exit status {plant.returncode})"
        for ecu in ecu_procs.values():
            if plant.returncode == 0 and ecu.poll() is None and not stops_itself \
                    and cfg.lockstep:
                try:
                    ecu.wait(timeout=2.0)  # it ends after its last tick
                except subprocess.TimeoutExpired:
                    pass  # terminated below; its report says what it was doing
        return None
    except ChildError as exc:
        return str(exc)
    finally:
        kids.terminate_all()
        if cfg.interface == "unixcan" and cfg.channel:
            from canlayer.transport.unixcan import sweep_channel

            sweep_channel(cfg.channel)  # a child killed after the stop timeout left its socket


def _report_error(path: Path) -> str | None:
    try:
        return read_report(path).get("error")
    except RunError:
        return None


def _run_threads(cfg: RunConfig, setpoints: Sequence[float],
                 stop: threading.Event) -> str | None:
    # python-can's virtual bus (the same channel registry: a can.Bus(interface="virtual") of
    # this process on the channel joins it), with a cheaper copy per frame
    ecu_bus = VirtualBus(channel=cfg.channel, receive_own_messages=False)
    plant_bus = VirtualBus(channel=cfg.channel, receive_own_messages=False)
    if cfg.lockstep:
        return _run_one_thread(cfg, setpoints, stop, ecu_bus, plant_bus)
    ecu_stop = threading.Event()
    errors: list[BaseException] = []
    ready = threading.Barrier(2)
    t0 = {"ns": 0}

    def start() -> int:
        if ready.wait() == 0:
            t0["ns"] = time.monotonic_ns() + int(START_DELAY_S * 1e9)
        ready.wait()  # both see the same t0
        return t0["ns"]

    def ecu_body() -> None:
        try:
            run_ecu_node(cfg, ecu_bus, ecu_stop, start)
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)
            ready.abort()

    th = threading.Thread(target=ecu_body, name="ecu", daemon=True)
    th.start()
    try:
        try:
            run_plant_node(cfg, plant_bus, stop, start, setpoints,
                           progress=progress_printer())
        except threading.BrokenBarrierError:
            pass
    finally:
        ecu_stop.set()
        th.join(timeout=3.0)  # a hung firmware task never returns: its watchdog reported it
        ecu_bus.shutdown()
        plant_bus.shutdown()
    if errors:
        raise errors[0]
    return None


def _run_one_thread(cfg: RunConfig, setpoints: Sequence[float], stop: threading.Event,
                    ecu_bus: can.BusABC, plant_bus: can.BusABC) -> str | None:
    """A virtual lockstep run: both nodes in this thread. The protocol strictly alternates, so
    the plant gives the ECU a turn whenever it waits for the ECU's frames (``run_plant``'s
    ``peer``); no thread switch and no wake-up per tick. Each node keeps its own bus: the
    frames still go through python-can's virtual channel, where other members may join."""
    ecu_stop = threading.Event()
    try:
        session = EcuSession(cfg)
        lk = session.lockstep(ecu_bus, ecu_stop)
        try:
            run_plant_node(cfg, plant_bus, stop, lambda: (lk.begin(), time.monotonic_ns())[1],
                           setpoints, progress=progress_printer(), peer=lk.turn)
        finally:
            ecu_stop.set()
            session.finish(lk.end(), ecu_stop)
    finally:
        ecu_bus.shutdown()
        plant_bus.shutdown()
    return None


def _failure(cfg: RunConfig, rundir: Path, stopped: bool, reason: str | None,
             n: int) -> str | None:
    """The run's failure from what the nodes reported (None: a clean run)."""
    if reason is not None:
        return reason
    plant = _read(rundir / PLANT_REPORT)
    ecu = _read(rundir / ECU_REPORT)
    if ecu is not None and ecu.get("watchdog_tick") is not None:
        # the root cause: in realtime a hung ECU stops reading, and the plant's sends to it
        # time out (SEND_TIMEOUT_S) before the watchdog (WATCHDOG_S) ends the ECU
        return ecu["error"]
    if plant is None:
        return "plant_report.json missing: the plant process did not finish"
    if plant.get("error"):
        return plant["error"]
    if ecu is not None and ecu.get("error"):
        return ecu["error"]
    flash = plant.get("flash")
    if flash is not None and flash.get("error"):
        return f"--flash: {flash['error']}"
    ticks = plant["plant"]["ticks"]
    if not stopped and ticks < n:
        return (f"the plant process was stopped at tick {ticks} of {n} (a signal to the child "
                "alone, or it ended early)")
    if ecu is None:
        return "ecu_report.json missing: the ECU process did not finish"
    # A run whose receivers show a second sender is not a clean run, even if both nodes ended
    # well: the trace may hold the effect of a forged frame (see second_sender_frames).
    n_foreign = second_sender_frames(ecu, plant)
    if n_foreign:
        return second_sender_error(n_foreign)
    return None


def prepare_rundir(rundir: Path, extra: Sequence[str] = ()) -> Path:
    """Create ``rundir`` and remove every result of an earlier run from it (``extra``: the
    target's own, ``Target.result_files``): a failed re-run never leaves an old log or plot
    beside the new config."""
    try:
        rundir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot use output directory {rundir}: {exc.strerror or exc}") from None
    for name in (*STALE_RESULTS, *extra):
        path = rundir / name
        try:
            if path.is_dir() and not path.is_symlink():
                raise IsADirectoryError(21, "is a directory, not an earlier result")
            path.unlink(missing_ok=True)
        except OSError as exc:
            raise RunError(f"cannot use output directory {rundir}: {name}: "
                           f"{exc.strerror or exc}") from None
    shutil.rmtree(rundir / TRACE_PARTS, ignore_errors=True)  # chunks of a killed run
    return rundir


def _read(path: Path) -> dict | None:
    try:
        return read_report(path)
    except RunError:
        return None


def run(cfg: RunConfig, announce: bool = False) -> dict:
    """Run one scenario; ``announce`` prints the bus (and any physical-bus note) to stderr."""
    target, setpoints, spec = validate(cfg)
    rundir = prepare_rundir(Path(cfg.out), target.result_files)
    try:
        check_bus_is_ours(cfg)
    except TransportError as exc:
        raise RunError(str(exc)) from None
    if announce:
        hint = (f" (python -m can.logger -i unixcan -c {cfg.channel} joins it)"
                if cfg.interface == "unixcan" else "")
        print(f"bus: {cfg.interface} channel {cfg.channel}{hint}", file=sys.stderr)
        if cfg.bus_note:
            print(f"note: {cfg.bus_note}", file=sys.stderr)
        if cfg.rt_wanted and cfg.interface == "virtual":
            print(f"note: {THREADS_NOTE}", file=sys.stderr)
    cfg.save(rundir)
    (rundir / "bus.dbc").write_text(spec.merged_dbc_text())
    stop = threading.Event()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):  # type: ignore[no-untyped-def]
        stop.set()

    for s in previous:
        signal.signal(s, on_signal)
    try:
        if cfg.interface == "virtual":
            reason = _run_threads(cfg, setpoints, stop)
        else:
            reason = _run_processes(cfg, target, rundir, stop, announce)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    failure = _failure(cfg, rundir, stop.is_set(), reason, n_ticks(cfg))
    try:
        metrics = assemble_metrics(cfg, target, spec, rundir)
    except RunError as exc:
        if failure is None and not stop.is_set():
            raise
        metrics = {"error": failure or str(exc), "partial": True}
    metrics["interrupted"] = stop.is_set()
    metrics["error"] = failure
    write_json(rundir / "metrics.json", metrics)
    if cfg.plot and (rundir / "trace.npz").exists():
        try:
            write_plot(cfg, target, spec, rundir)
        except (OSError, ValueError, KeyError):
            pass  # a partial trace too short to draw is not the run's failure
    if cfg.plot and not cfg.lockstep:
        try:
            write_timing_plot(cfg, rundir)
        except (OSError, ValueError, KeyError, RunError):
            pass  # no report, or no histogram in it (a run stopped at start-up)
    if stop.is_set():
        raise RunInterrupted(f"interrupted; partial results in {rundir}/")
    if failure is not None:
        raise RunFailed(f"{failure}; partial results in {rundir}/")
    return metrics


QUIET_CHECK_S = 0.2  # a socketcan bus must carry no frame for this long before a run starts


def check_bus_is_ours(cfg: RunConfig) -> None:
    """Refuse a channel that other members or other traffic are on (unless ``share_bus``)."""
    if cfg.share_bus or cfg.interface == "virtual":
        return
    if cfg.interface == "unixcan":
        from canlayer.transport.unixcan import live_members

        members = live_members(cfg.channel or "")
        if members:
            raise RunError(
                f"unixcan channel {cfg.channel!r} already has {len(members)} member(s) "
                f"({', '.join(members[:3])}): another run or tool is on it; use another "
                "--channel, or --share-bus to join it anyway")
        return
    from canlayer.transport import open_bus

    with open_bus(cfg.interface, cfg.channel or "") as bus:
        msg = bus.recv(timeout=QUIET_CHECK_S)
    if msg is not None:
        raise RunError(
            f"{cfg.interface} {cfg.channel} is not quiet (frame 0x{msg.arbitration_id:X} within "
            f"{QUIET_CHECK_S:g} s): another run or node is on it; stop it, use another "
            "interface, or --share-bus to run anyway")
