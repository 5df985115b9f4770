"""The bodies of a run's two nodes, the same in a child process or a thread.

``run_ecu_node`` builds the target's ECU from the bus's DBC and runs its timing driver under a
task watchdog; ``run_plant_node`` builds the plant (bench + node), records every frame it sends
or receives in ``frames.log`` and the per-tick trace in ``trace.npz``. Each writes its report
atomically, also when its loop ended with an error or a stop request.

In lockstep the plant process also runs a :class:`ShadowReceiver`: the ECU's COM receive once
more, fed only the frames the plant sent, at the ticks the ECU processes them. What it counts
(conflicts, resynchronisations) is what the bench's own frames (its faults included) explain;
anything more that the ECU reports came from someone else on the bus (``hil.run.results``).
"""

from __future__ import annotations

import json
import os
import resource
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import can
import numpy as np

from canlayer.com import ComRx
from canlayer.framelog import FrameLog
from canlayer.timebase import TICK_S
from firmware.node import build_com_rx, make_ecu
from hil.run.config import RunConfig, n_ticks
from hil.run.drivers import (
    EcuLockstep,
    LoopStats,
    StartClock,
    TaskWatchdog,
    realtime_policy,
    run_ecu_lockstep,
    run_ecu_realtime,
    run_plant,
)
from hil.run.rt import RtMeans
from hil.tester.lockstep import LockstepTester, TesterPlant
from plant_emulator.faults import ecu_stop_tick, frame_faults
from plant_emulator.node import PlantNode

WATCHDOG_S = 1.0  # a firmware tick that has not returned after this long has hung
ECU_REPORT = "ecu_report.json"
PLANT_REPORT = "plant_report.json"
TRACE_PARTS = "trace.parts"  # the trace's chunk files while the plant runs (trace.py)

RtApply = Callable[[], RtMeans]  # applies a process's real-time means (hil.run.rt), says which


def _means(rt_apply: RtApply | None) -> tuple[RtMeans, dict]:
    """Apply the real-time means (a child process in realtime mode; none in a thread) once the
    node is built; returns them and their record for the report (with the spin margin used)."""
    means = rt_apply() if rt_apply is not None else RtMeans()
    policy = realtime_policy(means.fifo, means.gc_frozen)
    return means, {**means.as_dict(), "spin_us": policy.spin_ns // 1000}


class EcuSession:
    """The ECU of a run, built from the bus's DBC, under its task watchdog; :meth:`finish`
    writes its report (also when its loop ended with an error or a stop request)."""

    def __init__(self, cfg: RunConfig, after_watchdog: Callable[[], None] | None = None,
                 rt_apply: RtApply | None = None) -> None:
        target = cfg.get_target()
        faults = cfg.parsed_faults(target)
        self.cfg = cfg
        self.n = n_ticks(cfg)
        self.ecu = make_ecu(target.ecu, cfg.bus_spec(), cfg.calibration_overrides(target),
                            ecu_stop_tick(faults), ecu_stop_tick(faults, "ecu-hang"), cfg.fd,
                            cfg.nvm_dir(target), cfg.key(), cfg.downgrades)
        self.path = Path(cfg.out) / ECU_REPORT
        # the target's probe of the ECU's RAM (hil.targets.EcuProbe), called after each tick
        self.probe = (target.probe.attach(self.ecu, Path(cfg.out))
                      if target.probe is not None else None)
        self.ecu.after_tick = self.probe
        self.after_watchdog = after_watchdog
        self.record: dict = {}
        self.wdg = TaskWatchdog(WATCHDOG_S, self._trip)
        self.means, rec = _means(rt_apply)  # the watchdog's thread exists: it gets them too
        self.record.update(rec)

    def _trip(self, tick: int) -> None:
        ecu = self.ecu
        error = (f"ECU watchdog: the firmware task did not return for {WATCHDOG_S:g} s at "
                 f"tick {tick} (hung)")
        write_json(self.path, {"ecu": ecu.report(), "loop": {"error": error}, "error": error,
                               "watchdog_tick": tick, "interrupted": False,
                               "rt_means": self.record})
        if self.after_watchdog is not None:
            self.after_watchdog()  # a child process ends here, as a watchdog resets the MCU
        ecu.reset_requested = True  # in a thread: the stuck task is let go

    def lockstep(self, bus: can.BusABC, stop: threading.Event) -> EcuLockstep:
        return EcuLockstep(self.ecu, bus, stop, self.n, self.wdg)

    def run(self, bus: can.BusABC, stop: threading.Event, start: StartClock) -> LoopStats:
        if self.cfg.lockstep:
            return run_ecu_lockstep(self.ecu, bus, stop, start, self.n, self.wdg)
        return run_ecu_realtime(self.ecu, bus, stop, start, self.n, self.wdg,
                                realtime_policy(self.means.fifo, self.means.gc_frozen))

    def finish(self, st: LoopStats, stop: threading.Event) -> dict:
        self.wdg.close()
        if self.probe is not None:
            self.probe.close()
        if self.wdg.tripped_at is not None:  # a thread-mode ECU whose task returned after all
            return json.loads(self.path.read_text())
        ecu = self.ecu
        report = {"ecu": ecu.report(), "loop": st.summary(), "error": st.error,
                  "interrupted": stop.is_set() and st.ticks < self.n and not ecu.stopped,
                  "peak_rss_mb": peak_rss_mb(), "rt_means": self.record,
                  "histograms": st.histograms()}
        write_json(self.path, report)
        return report


def run_ecu_node(cfg: RunConfig, bus: can.BusABC, stop: threading.Event, start: StartClock,
                 ready: Callable[[], None] | None = None,
                 after_watchdog: Callable[[], None] | None = None,
                 rt_apply: RtApply | None = None) -> dict:
    session = EcuSession(cfg, after_watchdog, rt_apply)
    if ready is not None:
        ready()  # only once the firmware is built: a start-up failure is seen as one
    try:
        st = session.run(bus, stop, start)
    finally:
        session.wdg.close()
    return session.finish(st, stop)


class ShadowReceiver:
    """The ECU's COM receive (same messages, timeouts and checks), fed the plant's own frames
    of each tick and processed at that tick, as the lockstep ECU does (lockstep only: in
    realtime the ECU's tick of a frame depends on the clock). Its conflict and resync counts
    are those a receiver of the bench's traffic alone shows.

    Without a frame fault in the plan (``frame_faults``) the bench's stream has neither, so the
    shadow is not fed at all (``needed`` False): it costs a COM receive per tick otherwise."""

    def __init__(self, cfg: RunConfig) -> None:
        target = cfg.get_target()
        cal = target.ecu.build_calibration(cfg.calibration_overrides(target))
        self.rx: ComRx = build_com_rx(cfg.bus_spec(), target.ecu.node, target.ecu.signal_map,
                                      cal.rx_timeout_periods)
        self.needed = bool(frame_faults(cfg.parsed_faults(target)))

    def __call__(self, frames: Sequence[can.Message], k: int) -> None:
        rx = self.rx
        for msg in frames:
            if msg.arbitration_id in rx.by_id:
                rx.push(msg.arbitration_id, bytes(msg.data))
        rx.process(k)

    def report(self) -> dict:
        return {"rx_conflicts": self.rx.conflicts(), "rx_resyncs": self.rx.resyncs()}


def run_plant_node(cfg: RunConfig, bus: can.BusABC, stop: threading.Event, start: StartClock,
                   setpoints: Sequence[float], ready: Callable[[], None] | None = None,
                   progress: Callable[[int, int], None] | None = None,
                   alive: Callable[[], None] | None = None,
                   rt_apply: RtApply | None = None,
                   peer: Callable[[], bool] | None = None) -> dict:
    """Run the plant node; ``progress(k, n)`` after ticks, ``alive()`` while it packs its trace
    after the last one (seconds for a long run); ``peer``: the lockstep ECU of this thread
    (``run_plant``)."""
    target = cfg.get_target()
    spec = cfg.bus_spec()
    rundir = Path(cfg.out)
    faults = cfg.parsed_faults(target)
    bench = target.plant.build_bench(spec, setpoints, cfg.seed, cfg.plant)
    node = PlantNode(target.plant, spec, bench, setpoints, faults, cfg.lockstep,
                     trace_dir=rundir / TRACE_PARTS, fd=cfg.fd)
    tester = _flash_tester(cfg, target)
    if tester is not None:
        node = TesterPlant(node, tester)  # type: ignore[assignment]
    log = FrameLog(rundir / "frames.log", cfg.channel or "hil0", cfg.lockstep,
                   frozenset(spec.by_id), cfg.fd_data_bitrate)
    shadow = ShadowReceiver(cfg) if cfg.lockstep else None
    means, record = _means(rt_apply)
    if ready is not None:
        ready()
    try:
        st = run_plant(node, bus, log, cfg.lockstep, stop, start, progress, ecu_stop_tick(faults),
                       shadow if shadow is not None and shadow.needed else None,
                       realtime_policy(means.fifo, means.gc_frozen), peer)
    finally:
        log.close()
        node.trace.close(rundir / "trace.npz", alive)
    busload = log.meter.result() if log.meter.n else None
    report = {"plant": node.report(), "loop": st.summary(), "frames_logged": log.count,
              "foreign_frames": log.foreign, "bus_load_measured": busload, "error": st.error,
              "shadow": shadow.report() if shadow is not None else None,
              "peak_rss_mb": peak_rss_mb(), "rt_means": record, "histograms": st.histograms(),
              "interrupted": stop.is_set() and st.ticks < node.n_ticks,
              "flash": tester.report() if tester is not None else None}
    write_json(rundir / PLANT_REPORT, report)
    return report


def _flash_tester(cfg: RunConfig, target) -> LockstepTester | None:  # type: ignore[no-untyped-def]
    """``--flash IMAGE@S``: the bench's flash tool, starting at that tick."""
    spec = cfg.flash_at()
    if spec is None:
        return None
    from hil.tester.flash import load_image

    blob, _header = load_image(target.name, spec[0])
    return LockstepTester(target, blob, cfg.key(), round(spec[1] / TICK_S))


def progress_printer(prefix: str = "  ") -> Callable[[int, int], None]:
    """Progress lines for the user (stderr): simulated against wall time."""
    t0 = time.monotonic()
    state = {"last": 0.0}

    def show(k: int, n: int) -> None:
        now = time.monotonic()
        if now - state["last"] >= 1.0 or k == n:
            state["last"] = now
            print(f"{prefix}{k * TICK_S:7.2f} / {n * TICK_S:.2f} s simulated, "
                  f"{now - t0:6.1f} s wall", file=sys.stderr, flush=True)

    return show


def peak_rss_mb() -> float:
    """This process's peak resident memory, MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_json(path: Path, obj: object) -> None:
    """Write ``obj`` as JSON atomically: never a half-written report."""
    tmp = path.with_suffix(f".tmp{os.getpid()}.{threading.get_ident()}")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(repr(o))
