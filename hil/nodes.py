"""The bodies of a run's two nodes, the same in a child process or a thread.

``run_ecu_node`` builds the target's ECU from the bus's DBC and runs its timing driver;
``run_plant_node`` builds the plant (bench + node), records every frame it sends or receives in
``frames.log`` and the per-tick trace in ``trace.npz``. Each writes its report atomically.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from canlayer.busload import bus_load_from_frames
from canlayer.framelog import FrameLog
from canlayer.timebase import TICK_S
from firmware.node import make_ecu
from hil.config import RunConfig
from hil.drivers import run_ecu_lockstep, run_ecu_realtime, run_plant
from plant_emulator.faults import ecu_stop_tick
from plant_emulator.node import PlantNode


def run_ecu_node(cfg: RunConfig, bus: can.BusABC, stop: threading.Event,
                 ready: Callable[[], None] | None = None) -> dict:
    target = cfg.get_target()
    ecu = make_ecu(target.ecu, target.bus_spec(), cfg.calibration_overrides(target),
                   ecu_stop_tick(cfg.parsed_faults(target)))
    if ready is not None:
        ready()  # only once the firmware is built: a start-up failure is seen as one
    if cfg.lockstep:
        st = run_ecu_lockstep(ecu, bus, stop)
    else:
        st = run_ecu_realtime(ecu, bus, stop)
    report = {"ecu": ecu.report(), "loop": st.summary()}
    write_json(Path(cfg.out) / "ecu_report.json", report)
    return report


def run_plant_node(cfg: RunConfig, bus: can.BusABC, stop: threading.Event,
                   setpoints: np.ndarray, progress: bool = False) -> dict:
    target = cfg.get_target()
    spec = target.bus_spec()
    rundir = Path(cfg.out)
    bench = target.plant.make_bench(spec, setpoints, cfg.seed)
    node = PlantNode(target.plant, spec, bench, setpoints, cfg.parsed_faults(target),
                     cfg.lockstep)
    log = FrameLog(rundir / "frames.log", cfg.channel or "hil0", cfg.lockstep)
    t0 = time.monotonic()

    def show(k: int, n: int) -> None:
        if progress:
            print(f"  {k * TICK_S:7.2f} / {n * TICK_S:.2f} s simulated, "
                  f"{time.monotonic() - t0:6.1f} s wall", file=sys.stderr, flush=True)

    try:
        st = run_plant(node, bus, log, cfg.lockstep, stop, show)
    finally:
        log.close()
        np.savez(rundir / "trace.npz", **node.truncated_trace())
    busload = bus_load_from_frames(log.timestamps, log.dlcs) if log.timestamps else None
    report = {"plant": node.report(), "loop": st.summary(), "frames_logged": log.count,
              "bus_load_measured": busload, "interrupted": stop.is_set()}
    write_json(rundir / "plant_report.json", report)
    return report


def write_json(path: Path, obj: object) -> None:
    """Write ``obj`` as JSON atomically: never a half-written report."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(repr(o))
