"""A run's results: ``metrics.json`` from the node reports and the trace, ``plot.png``, and for
a realtime run ``timing.png`` (``hil.run.timing_plot``).

The generic part (timing, bus load, COM counters, ECU state and DTCs) is the same for every
target; the target adds its own metrics (``Target.metrics``, and its probe's from the files the
probe wrote, ``Target.probe``) and draws its plot. ECU states are
named by the DBC's value table of the ECU's ``EcuState`` signal.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from canlayer.busload import bus_load_from_dbc
from canlayer.dbc import BusSpec
from canlayer.timebase import TICK_S
from hil.errors import RunError
from hil.run.config import RunConfig
from hil.targets import Target
from plant_emulator.trace import TraceReader


def load_trace(rundir: Path) -> TraceReader:
    """The run's ``trace.npz``, read in chunks by the target's metrics and plot (a run of any
    length holds one chunk of the few columns they use)."""
    path = rundir / "trace.npz"
    try:
        return TraceReader(path)
    except (OSError, ValueError) as exc:  # missing (the plant did not finish) or torn
        raise RunError(f"no readable trace in {rundir}: {exc.strerror or exc}"
                       if isinstance(exc, OSError) else f"{path} is not a trace: {exc}") from None


def read_report(path: Path) -> dict:
    if not path.exists():
        raise RunError(f"{path.name} missing: the {path.stem.split('_')[0]} process did not finish")
    return json.loads(path.read_text())


def second_sender_frames(ecu: Mapping, plant: Mapping) -> int | None:
    """Frames that only a second sender on the bus explains, from the two node reports (None:
    no shadow receiver, i.e. not lockstep).

    A receiver's *conflicts* (a repeated counter with other content than the accepted frame)
    and *resyncs* (a move to another counter sequence) beyond those of the plant's shadow
    receiver, which saw the bench's frames alone (their faults included): at the ECU, a resync
    may also follow a genuine frame lost to an RX FIFO overrun, so as many resyncs as overruns
    are explained; at the plant none is (the ECU never repeats or skips a counter). Each one
    means a frame the bench did not send may have been accepted and used first. The same holds
    for a second sync naming the tick the ECU has just run (``sync_duplicates``): the plant
    sends one per tick, so either the ECU ticked on a forged one first or someone copied it."""
    shadow = plant.get("shadow")
    if shadow is None:
        return None
    e, p = ecu["ecu"], plant["plant"]
    n = max(0, e.get("rx_conflicts", 0) - shadow["rx_conflicts"])
    n += max(0, e.get("rx_resyncs", 0) - shadow["rx_resyncs"] - e.get("rx_fifo_overruns", 0))
    return n + e.get("sync_duplicates", 0) + p.get("rx_conflicts", 0) + p.get("rx_resyncs", 0)


def second_sender_error(n: int) -> str:
    return (f"a second sender on the bus: {n} received frame(s) reused the E2E counter of an "
            "accepted frame with other content, or moved a receiver to another counter "
            "sequence, which the bench's own frames do not explain (a replay or a forgery); a "
            "foreign frame may have been used, so this run is not its scenario (see "
            "rx_conflict_log in metrics.json)")


def ecu_states(target: Target, spec: BusSpec) -> dict[str, int]:
    """``{"INIT": 0, "RUN": 1, "LIMP": 2}`` from the DBC's value table of the ECU's state."""
    message, signal = target.ecu.status_state
    return {name: value for value, name in spec.choices(message, signal).items()}


TIMING_QUANTILES = ("p50", "p99", "p999", "max")


def loop_timing(role: str, loop: Mapping) -> dict:
    """One node's realtime timing under consistent keys ``<what>_<role>``: deadline misses,
    missed (skipped) periods, the longest run of consecutive misses, period jitter and wake-up
    latency (tick start minus its deadline) p50/p99/p99.9/max in us (None: not measured)."""
    out = {f"deadline_misses_{role}": loop.get("deadline_misses", 0),
           f"missed_periods_{role}": loop.get("missed_periods", 0),
           f"max_miss_run_{role}": loop.get("max_miss_run", 0),
           f"forced_yields_{role}": loop.get("forced_yields", 0),
           f"tx_dropped_{role}": loop.get("tx_dropped", 0),
           f"tx_backlog_max_{role}": loop.get("tx_backlog_max", 0)}
    for q in TIMING_QUANTILES:
        out[f"period_jitter_{q}_us_{role}"] = loop.get(f"period_jitter_{q}_us")
        out[f"wakeup_latency_{q}_us_{role}"] = loop.get(f"wakeup_{q}_us")
    return out


def assemble_metrics(cfg: RunConfig, target: Target, spec: BusSpec, rundir: Path) -> dict:
    tr = load_trace(rundir)
    ecu = read_report(rundir / "ecu_report.json")
    plant = read_report(rundir / "plant_report.json")
    values = target.ecu.params.resolve(cfg.calibration_overrides(target))
    own = target.metrics(tr, values, ecu_states(target, spec), cfg.plant_values(target))
    if target.probe is not None:
        own.update(target.probe.metrics(rundir, values))
    e, eloop, ploop, pp = ecu["ecu"], ecu["loop"], plant["loop"], plant["plant"]
    shadow = plant.get("shadow") or {}
    sim_s = plant["plant"]["ticks"] * TICK_S
    measured = plant.get("bus_load_measured") or {}
    dbc_load = bus_load_from_dbc(spec, lockstep=cfg.lockstep,
                                 fd_data_bitrate=cfg.fd_data_bitrate)
    return {
        **own,
        **loop_timing("ecu", eloop),
        **loop_timing("plant", ploop),
        "rt": cfg.rt,
        "rt_means": {"ecu": ecu.get("rt_means"), "plant": plant.get("rt_means")},
        "deadline_misses": eloop.get("deadline_misses", 0) + ploop.get("deadline_misses", 0),
        "deadline_misses_ecu": eloop.get("deadline_misses", 0),
        "deadline_misses_plant": ploop.get("deadline_misses", 0),
        "period_jitter_p50_us": eloop.get("period_jitter_p50_us"),
        "period_jitter_p99_us": eloop.get("period_jitter_p99_us"),
        "period_jitter_p999_us": eloop.get("period_jitter_p999_us"),
        "period_jitter_max_us": eloop.get("period_jitter_max_us"),
        "wakeup_latency_p50_us": eloop.get("wakeup_p50_us"),
        "wakeup_latency_p99_us": eloop.get("wakeup_p99_us"),
        "wakeup_latency_p999_us": eloop.get("wakeup_p999_us"),
        "wakeup_latency_max_us": eloop.get("wakeup_max_us"),
        "missed_periods_ecu": eloop.get("missed_periods", 0),
        "max_miss_run_ecu": eloop.get("max_miss_run", 0),
        "plant_period_jitter_p99_us": ploop.get("period_jitter_p99_us"),
        "realtime_factor": sim_s / ploop["wall_s"] if ploop.get("wall_s") else None,
        "task_1ms_median_us": eloop.get("task_1ms_median_us"),
        "task_1ms_p99_us": eloop.get("task_1ms_p99_us"),
        "loop_median_us": eloop.get("loop_median_us"),
        "bus_load_pct": measured.get("max_pct", dbc_load["total_pct"]),
        "bus_load_dbc_pct": dbc_load["total_pct"],
        "can_fd_data_bitrate": cfg.fd_data_bitrate,
        "frames_rejected": e["rejected_crc"] + e["rejected_counter"] + e["rejected_mac"],
        "frames_rejected_crc": e["rejected_crc"],
        "frames_rejected_counter": e["rejected_counter"],
        "frames_rejected_mac": e["rejected_mac"],  # SecOC: a wrong MAC or a replay
        "frames_rejected_by_plant": plant["plant"]["command_rejected_crc"]
        + plant["plant"]["command_rejected_counter"] + plant["plant"]["command_rejected_mac"],
        "secoc": cfg.secoc().enabled,
        "rx_invalidations": e["rx_invalidations"],
        "sync_rejected": e["sync_rejected"],
        "sync_rejected_by_kind": {k: e.get(f"sync_rejected_{k}", 0)
                                  for k in ("crc", "counter", "stale", "filtered", "mac")},
        "rx_timeouts": e["rx_timeouts"],
        # frames a CAN controller's acceptance filter drops: foreign ids, 29-bit, RTR, length
        "rx_filtered_ecu": e["rx_filtered_id"] + e["rx_filtered_format"]
        + e["rx_filtered_length"],
        "rx_filtered_ecu_by_kind": {"id": e["rx_filtered_id"], "format": e["rx_filtered_format"],
                                    "length": e["rx_filtered_length"]},
        "rx_filtered_plant": pp["rx_filtered"],
        "rx_filtered_plant_by_kind": pp.get("rx_filtered_by_kind"),
        "tick_end_rejected": pp.get("tick_end_rejected", 0),
        "frames_rejected_by_plant_all": plant["plant"]["rx_rejected_crc"]
        + plant["plant"]["rx_rejected_counter"] + plant["plant"]["rx_rejected_mac"],
        "rx_fifo_overruns": e["rx_fifo_overruns"],
        # E2E evidence of a second sender (hil.run.results.second_sender_frames)
        "rx_conflicts_ecu": e.get("rx_conflicts", 0),
        "rx_resyncs_ecu": e.get("rx_resyncs", 0),
        "rx_conflicts_plant": pp.get("rx_conflicts", 0),
        "rx_resyncs_plant": pp.get("rx_resyncs", 0),
        "rx_conflicts_explained": shadow.get("rx_conflicts"),
        "rx_resyncs_explained": shadow.get("rx_resyncs"),
        "sync_duplicates": e.get("sync_duplicates", 0),
        "second_sender_frames": second_sender_frames(ecu, plant),
        "rx_conflict_log": {"ecu": e.get("rx_conflict_log", []),
                            "plant": pp.get("rx_conflict_log", [])},
        "tx_saturations": e["tx_saturations"],
        # the ECU's UDS channel: requests answered (negatively), its frames, resets by 0x11
        "uds": {"requests": e.get("uds_requests", 0), "negative": e.get("uds_negative", 0),
                "frames_sent": e.get("uds_frames_sent", 0), "resets": e.get("resets", 0)},
        "boot": e.get("boot"),
        "flash": plant.get("flash"),  # --flash: the bench's flash tool, its result or error
        "width_checked": e["width_checked"],
        "width_violations": e["width_violations"],
        "final_state": e["final_state"],
        "dtcs": e["dtcs"],
        "limp_entered_ms": e["limp_entered_ms"],
        "lockstep_lost_at_ms": ploop.get("lockstep_lost_at_tick"),
        "watchdog_tick": ecu.get("watchdog_tick"),
        "frames_logged": plant["frames_logged"],
        "foreign_frames": plant.get("foreign_frames", 0),
        "peak_rss_mb_ecu": ecu.get("peak_rss_mb"),
        "peak_rss_mb_plant": plant.get("peak_rss_mb"),
        "simulated_s": sim_s,
        "target": target.name,
        "mode": cfg.mode,
        "transport": cfg.interface,
        "channel": cfg.channel,
        "seed": cfg.seed,
        "cal_file": cfg.cal_file,
        "plant_file": cfg.plant_file,
        "plant_params": cfg.plant_values(target),
        **target.option_values(values),
    }


def write_plot(cfg: RunConfig, target: Target, spec: BusSpec, rundir: Path) -> None:
    tr = load_trace(rundir)
    values = target.ecu.params.resolve(cfg.calibration_overrides(target))
    opts = ", ".join(f"{k} {v}" for k, v in target.option_values(values).items())
    title = (f"{target.name.upper()} {cfg.profile_csv or cfg.profile}, {cfg.mode}, "
             f"{cfg.interface}{', ' + opts if opts else ''}, seed {cfg.seed}")
    target.plot(tr, rundir / "plot.png", title, ecu_states(target, spec), values)


def write_timing_plot(cfg: RunConfig, rundir: Path) -> None:
    """``timing.png``: wake-up latency and period jitter histograms of both nodes (realtime)."""
    from hil.run.timing_plot import plot_timing

    reports = {role: read_report(rundir / f"{role}_report.json") for role in ("ecu", "plant")}
    title = (f"{cfg.target.upper()} realtime, {cfg.interface}, {cfg.duration_s:g} s, "
             f"--rt {cfg.rt}")
    plot_timing(reports, rundir / "timing.png", title)
