"""``hil run A+B``: the ECUs and plants of several targets on one bus, in one run.

Each member is the run of one target as ``hil run TARGET`` would make it (its own profile,
calibration, faults, outputs in ``OUT/<target>/``: ``metrics.json``, ``trace.npz``,
``plot.png``), except that the bus carries every member's frames: its DBC is the union of the
members' (``RunConfig.bus_targets``), one ``BENCH_SYNC`` per tick ticks every ECU, and one
``frames.log`` (``OUT/frames.log``) records the whole bus. The ECUs run as before, one per
process (or in the runner's thread on ``virtual``); the plants run together in one process as a
:class:`~plant_emulator.node.PlantGroup`, which sends the sync once every member has sent its
frames and integrates once every ECU's tick-end frame is in. Nothing else changes: an ECU's
acceptance filter drops the other target's frames, a plant's COM the other's actuation
(counted in each member's ``rx_filtered_*``), so a member's trace is the trace it has alone.

``OUT/metrics.json`` holds every member's metrics under ``members`` and what is the bus's: the
planned and measured load, the frames logged, and per member the foreign frames its ECU and
its plant filtered (``cross_talk``). Lockstep only, for now.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can

from canlayer.busload import FD_DATA_BITRATE_DEFAULT, bus_load_from_dbc
from canlayer.framelog import FrameLog
from canlayer.timebase import TICK_S
from canlayer.transport.virtual import VirtualBus
from hil.errors import RunError
from hil.run.config import RunConfig, n_ticks, setpoints_for, validate
from hil.run.drivers import run_plant
from hil.run.nodes import (
    PLANT_REPORT,
    TRACE_PARTS,
    EcuSession,
    RtApply,
    _means,
    peak_rss_mb,
    progress_printer,
    write_json,
)
from hil.targets import TargetError, get_target
from plant_emulator.faults import ecu_stop_tick
from plant_emulator.node import PlantGroup, PlantNode

SEP = "+"
SYSTEM_CONFIG = "system_config.json"


def member_names(name: str) -> list[str]:
    """``"etb+winch"`` -> ``["etb", "winch"]`` (RunError for an unknown or repeated one)."""
    names = [n.strip() for n in name.split(SEP)]
    if len(names) < 2 or len(set(names)) != len(names):
        raise RunError(f"bad system {name!r}: two or more different targets joined by '+'")
    for n in names:
        try:
            get_target(n)
        except TargetError as exc:
            raise RunError(str(exc)) from None
    return names


@dataclass
class SystemConfig:
    """A run of several targets on one bus (``system_config.json`` in the run's folder)."""

    members: list[str]
    profiles: dict[str, str] = field(default_factory=dict)  # member: profile (else its default)
    sets: dict[str, dict[str, str]] = field(default_factory=dict)  # member: --set values
    faults: dict[str, list[str]] = field(default_factory=dict)  # member: --fault specs
    duration_s: float = 2.0
    mode: str = "lockstep"
    transport: str = "auto"
    channel: str | None = None
    seed: int = 0
    out: str = "out/run"
    interface: str = ""
    plot: bool = True
    share_bus: bool = False
    # CAN FD by default: two 1 kHz loops do not fit classic CAN at 1 Mbit/s (77 % worst case)
    fd_data_bitrate: int | None = FD_DATA_BITRATE_DEFAULT

    @property
    def name(self) -> str:
        return SEP.join(self.members)

    def save(self, rundir: Path) -> None:
        (rundir / SYSTEM_CONFIG).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, rundir: Path) -> SystemConfig:
        return cls(**json.loads((rundir / SYSTEM_CONFIG).read_text()))

    def member_config_first(self) -> RunConfig:
        """The first member's configuration: the bus and the run's clock for the plants."""
        return self.member_config(self.members[0])

    def member_dir(self, member: str) -> Path:
        return Path(self.out) / member

    def member_config(self, member: str) -> RunConfig:
        return RunConfig(
            target=member, duration_s=self.duration_s,
            profile=self.profiles.get(member) or get_target(member).default_profile,
            mode=self.mode, transport=self.transport, channel=self.channel, seed=self.seed,
            sets=dict(self.sets.get(member, {})), faults=list(self.faults.get(member, [])),
            out=str(self.member_dir(member)), interface=self.interface, plot=self.plot,
            share_bus=self.share_bus, fd_data_bitrate=self.fd_data_bitrate,
            bus_targets=[m for m in self.members if m != member])


def validate_system(sc: SystemConfig) -> list[RunConfig]:
    """Every member's configuration, checked as ``hil run`` checks one (its bus the union);
    the first member's bus choice is every member's."""
    if sc.mode != "lockstep":
        raise RunError(f"a run of several targets ({sc.name}) runs in lockstep only, for now")
    unknown = (set(sc.profiles) | set(sc.sets) | set(sc.faults)) - set(sc.members)
    if unknown:
        raise RunError(f"{sorted(unknown)[0]!r} is not a member of {sc.name}")
    cfgs = []
    for member in sc.members:
        cfg = sc.member_config(member)
        try:
            validate(cfg)
        except RunError as exc:
            raise RunError(f"{member}: {exc}") from None
        if not cfgs:
            sc.interface, sc.channel = cfg.interface, cfg.channel
        cfg.interface, cfg.channel = sc.interface, sc.channel
        cfgs.append(cfg)
    secoc = {m: c.secoc() for m, c in zip(sc.members, cfgs, strict=True)}
    if len(set(secoc.values())) > 1:
        shown = ", ".join(f"{m} secoc={'on' if s.enabled else 'off'} key id {s.key_id}"
                          for m, s in secoc.items())
        raise RunError(f"the members of {sc.name} share one bus, so one SecOC setting: {shown}")
    return cfgs


# ---------------------------------------------------------------------------- the plant side
def run_plant_group_node(sc: SystemConfig, bus: can.BusABC, stop: threading.Event,
                         start: Callable[[], int], ready: Callable[[], None] | None = None,
                         progress: Callable[[int, int], None] | None = None,
                         alive: Callable[[], None] | None = None,
                         rt_apply: RtApply | None = None,
                         peer: Callable[[], bool] | None = None) -> dict:
    """Every member's plant in one :class:`PlantGroup` on ``bus``; writes each member's
    ``plant_report.json`` and ``trace.npz`` and the bus's ``frames.log``."""
    cfgs = [sc.member_config(m) for m in sc.members]
    spec = cfgs[0].bus_spec()
    nodes = []
    for i, cfg in enumerate(cfgs):
        target = cfg.get_target()
        setpoints = setpoints_for(cfg, target)
        bench = target.plant.build_bench(spec, setpoints, cfg.seed, cfg.plant)
        nodes.append(PlantNode(target.plant, spec, bench, setpoints, cfg.parsed_faults(target),
                               cfg.lockstep, trace_dir=sc.member_dir(cfg.target) / TRACE_PARTS,
                               sync=i == 0, fd=cfg.fd))
    group = PlantGroup(nodes)
    log = FrameLog(Path(sc.out) / "frames.log", sc.channel or "hil0", True,
                   frozenset(spec.by_id), sc.fd_data_bitrate)
    stops = [t for c in cfgs if (t := ecu_stop_tick(c.parsed_faults())) is not None]
    means, record = _means(rt_apply)
    if ready is not None:
        ready()
    try:
        st = run_plant(group, bus, log, True, stop, start, progress, min(stops, default=None),
                       None, None, peer)
    finally:
        log.close()
        for cfg, node in zip(cfgs, nodes, strict=True):
            node.trace.close(sc.member_dir(cfg.target) / "trace.npz", alive)
    busload = log.meter.result() if log.meter.n else None
    reports = {}
    for cfg, node in zip(cfgs, nodes, strict=True):
        report = {"plant": node.report(), "loop": st.summary(), "frames_logged": log.count,
                  "foreign_frames": log.foreign, "bus_load_measured": busload,
                  "error": st.error, "shadow": None, "peak_rss_mb": peak_rss_mb(),
                  "rt_means": record, "histograms": st.histograms(),
                  "interrupted": stop.is_set() and st.ticks < node.n_ticks}
        write_json(sc.member_dir(cfg.target) / PLANT_REPORT, report)
        reports[cfg.target] = report
    return {"error": st.error, "members": reports}


def run_system_threads(sc: SystemConfig, cfgs: Sequence[RunConfig],
                       stop: threading.Event) -> str | None:
    """A ``virtual`` lockstep run in this thread: the group plant gives every ECU a turn
    whenever it waits (``run_plant``'s ``peer``)."""
    ecu_stop = threading.Event()
    buses = [VirtualBus(channel=sc.channel, receive_own_messages=False) for _ in cfgs]
    plant_bus = VirtualBus(channel=sc.channel, receive_own_messages=False)
    try:
        sessions = [EcuSession(cfg) for cfg in cfgs]
        lks = [s.lockstep(b, ecu_stop) for s, b in zip(sessions, buses, strict=True)]

        def turns() -> bool:
            took = False
            for lk in lks:
                took = lk.turn() or took
            return took

        def begin() -> int:
            for lk in lks:
                lk.begin()
            return time.monotonic_ns()

        try:
            run_plant_group_node(sc, plant_bus, stop, begin, progress=progress_printer(),
                                 peer=turns)
        finally:
            ecu_stop.set()
            for s, lk in zip(sessions, lks, strict=True):
                s.finish(lk.end(), ecu_stop)
    finally:
        for b in (*buses, plant_bus):
            b.shutdown()
    return None


def cross_talk(m: dict) -> dict:
    """The other members' frames a member filtered: its ECU's acceptance filter (foreign ids)
    and its plant's COM (the other's actuation among them)."""
    return {"ecu_filtered_foreign_ids": (m.get("rx_filtered_ecu_by_kind") or {}).get("id"),
            "plant_filtered_foreign_ids": (m.get("rx_filtered_plant_by_kind") or {}).get("id")}


def bus_metrics(sc: SystemConfig, cfgs: Sequence[RunConfig], members: dict[str, dict]) -> dict:
    """What belongs to the bus, not to a member: load, frames, the cross-talk filtered."""
    spec = cfgs[0].bus_spec()
    planned = bus_load_from_dbc(spec, lockstep=True, fd_data_bitrate=sc.fd_data_bitrate)
    # a secured bus (SecOC) has 16-byte frames: it exists on CAN FD only
    classic = bus_load_from_dbc(spec, lockstep=True) if spec.secoc_key_id is None else None
    first = next(iter(members.values()), {})
    return {
        "target": sc.name,
        "members": members,
        "bus_load_dbc_pct": planned["total_pct"],
        "bus_load_dbc_pct_classic": classic["total_pct"] if classic else None,
        "can_fd_data_bitrate": sc.fd_data_bitrate,
        "bus_load_pct": first.get("bus_load_pct"),
        "frames_logged": first.get("frames_logged"),
        "realtime_factor": first.get("realtime_factor"),
        "simulated_s": n_ticks(cfgs[0]) * TICK_S,
        "cross_talk": {m: cross_talk(v) for m, v in members.items()},
    }


def run_system(sc: SystemConfig, announce: bool = False) -> dict:
    """Run the members together; every member's results in ``OUT/<member>/``, the bus's and
    all members' metrics in ``OUT/metrics.json``. Raises like :func:`hil.run.runner.run`."""
    import signal

    from canlayer.transport import TransportError
    from hil.errors import RunFailed, RunInterrupted
    from hil.run.results import assemble_metrics, write_plot
    from hil.run.runner import _failure, check_bus_is_ours, prepare_rundir, run_children

    cfgs = validate_system(sc)
    rundir = prepare_rundir(Path(sc.out))
    (rundir / SYSTEM_CONFIG).unlink(missing_ok=True)
    for cfg in cfgs:
        prepare_rundir(Path(cfg.out), cfg.get_target().result_files)
    try:
        check_bus_is_ours(cfgs[0])
    except TransportError as exc:
        raise RunError(str(exc)) from None
    if announce:
        print(f"bus: {sc.interface} channel {sc.channel}: {', '.join(sc.members)}",
              file=sys.stderr)
    sc.save(rundir)
    for cfg in cfgs:
        cfg.save(Path(cfg.out))
    spec = cfgs[0].bus_spec()
    (rundir / "bus.dbc").write_text(spec.merged_dbc_text())
    stop = threading.Event()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):  # type: ignore[no-untyped-def]
        stop.set()

    for s in previous:
        signal.signal(s, on_signal)
    try:
        if sc.interface == "virtual":
            reason = run_system_threads(sc, cfgs, stop)
        else:
            stops_itself = any(ecu_stop_tick(c.parsed_faults()) is not None for c in cfgs)
            reason = run_children(cfgs[0], {f"ecu:{c.target}": Path(c.out) for c in cfgs},
                                  ("plant-group", rundir), stop, stops_itself, announce)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    failures, members = [], {}
    for cfg in cfgs:
        mdir = Path(cfg.out)
        failure = _failure(cfg, mdir, stop.is_set(), reason, n_ticks(cfg))
        try:
            m = assemble_metrics(cfg, cfg.get_target(), spec, mdir)
        except RunError as exc:
            if failure is None and not stop.is_set():
                raise
            m = {"error": failure or str(exc), "partial": True}
        m["interrupted"] = stop.is_set()
        m["error"] = failure
        write_json(mdir / "metrics.json", m)
        if cfg.plot and (mdir / "trace.npz").exists():
            try:
                write_plot(cfg, cfg.get_target(), spec, mdir)
            except (OSError, ValueError, KeyError):
                pass  # a partial trace too short to draw is not the run's failure
        members[cfg.target] = m
        if failure is not None:
            failures.append(f"{cfg.target}: {failure}")
    metrics = bus_metrics(sc, cfgs, members)
    metrics["error"] = "; ".join(failures) or None
    metrics["interrupted"] = stop.is_set()
    write_json(rundir / "metrics.json", metrics)
    if stop.is_set():
        raise RunInterrupted(f"interrupted; partial results in {rundir}/")
    if failures:
        raise RunFailed(f"{metrics['error']}; partial results in {rundir}/")
    return metrics
