"""``hil run``: validate a scenario, start the plant and the ECU, collect the results.

The ``virtual`` transport runs both nodes in this process (two threads on python-can's in-process
bus); ``unix`` and ``socketcan`` start them as child processes (``hil.processes``). On Ctrl-C or
SIGTERM the runner stops the nodes, waits for their results and the frame log, and only then
exits. Everything a user can get wrong is checked by ``hil.config.validate`` before any process
starts.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import can
import numpy as np

from hil.config import RunConfig, RunError, validate
from hil.nodes import run_ecu_node, run_plant_node, write_json
from hil.processes import CHILD_STOP_TIMEOUT_S, ChildError, Children
from hil.results import assemble_metrics, load_trace, write_plot
from hil.targets import Target
from plant_emulator.faults import ecu_stop_tick

STALE_RESULTS = ("metrics.json", "ecu_report.json", "plant_report.json", "trace.npz")

__all__ = ["RunConfig", "RunError", "load_trace", "run"]


def _run_processes(cfg: RunConfig, target: Target, rundir: Path, stop: threading.Event) -> None:
    kids = Children()
    try:
        ecu = kids.start("ecu", rundir)
        kids.wait_ready("ecu")
        plant = kids.start("plant", rundir)
        stops_itself = ecu_stop_tick(cfg.parsed_faults(target)) is not None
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
    except ChildError as exc:
        raise RunError(str(exc)) from None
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
    target, setpoints, spec = validate(cfg)
    rundir = Path(cfg.out)
    try:
        rundir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot create output directory {rundir}: {exc.strerror}") from None
    for stale in STALE_RESULTS:
        (rundir / stale).unlink(missing_ok=True)
    cfg.save(rundir)
    (rundir / "bus.dbc").write_text(spec.merged_dbc_text())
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
            _run_processes(cfg, target, rundir, stop)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    metrics = assemble_metrics(cfg, target, spec, rundir)
    metrics["interrupted"] = stop.is_set()
    write_json(rundir / "metrics.json", metrics)
    if cfg.plot:
        write_plot(cfg, target, spec, rundir)
    return metrics
