"""A run's results: ``metrics.json`` from the node reports and the trace, ``plot.png``, and for
a realtime run ``timing.png`` (``hil.timing_plot``).

The generic part (timing, bus load, COM counters, ECU state and DTCs) is the same for every
target; the target adds its own metrics (``Target.metrics``) and draws its plot. ECU states are
named by the DBC's value table of the ECU's ``EcuState`` signal.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from canlayer.busload import bus_load_from_dbc
from canlayer.dbc import BusSpec
from canlayer.timebase import TICK_S
from hil.config import RunConfig, RunError
from hil.targets import Target


class LazyTrace(Mapping[str, np.ndarray]):
    """``trace.npz`` read one column at a time, when asked for: metrics and the plot of a long
    run load the few columns they use, not the whole trace."""

    def __init__(self, path: Path) -> None:
        self.path = path
        with np.load(path) as z:
            self._names = list(z.files)
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._cache:
            if key not in self._names:
                raise KeyError(key)
            with np.load(self.path) as z:
                self._cache[key] = z[key]
        return self._cache[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


def load_trace(rundir: Path) -> Mapping[str, np.ndarray]:
    path = rundir / "trace.npz"
    try:
        return LazyTrace(path)
    except (OSError, ValueError) as exc:  # missing (the plant did not finish) or torn
        raise RunError(f"no readable trace in {rundir}: {exc.strerror or exc}"
                       if isinstance(exc, OSError) else f"{path} is not a trace: {exc}") from None


def read_report(path: Path) -> dict:
    if not path.exists():
        raise RunError(f"{path.name} missing: the {path.stem.split('_')[0]} process did not finish")
    return json.loads(path.read_text())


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
    own = target.metrics(tr, values, ecu_states(target, spec))
    e, eloop, ploop = ecu["ecu"], ecu["loop"], plant["loop"]
    sim_s = plant["plant"]["ticks"] * TICK_S
    measured = plant.get("bus_load_measured") or {}
    dbc_load = bus_load_from_dbc(spec, lockstep=cfg.lockstep)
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
        "frames_rejected": e["rejected_crc"] + e["rejected_counter"],
        "frames_rejected_crc": e["rejected_crc"],
        "frames_rejected_counter": e["rejected_counter"],
        "frames_rejected_by_plant": plant["plant"]["command_rejected_crc"]
        + plant["plant"]["command_rejected_counter"],
        "rx_invalidations": e["rx_invalidations"],
        "sync_rejected": e["sync_rejected"],
        "rx_timeouts": e["rx_timeouts"],
        # frames a CAN controller's acceptance filter drops: foreign ids, 29-bit, RTR, length
        "rx_filtered_ecu": e["rx_filtered_id"] + e["rx_filtered_format"]
        + e["rx_filtered_length"],
        "rx_filtered_ecu_by_kind": {"id": e["rx_filtered_id"], "format": e["rx_filtered_format"],
                                    "length": e["rx_filtered_length"]},
        "rx_filtered_plant": plant["plant"]["rx_filtered"],
        "frames_rejected_by_plant_all": plant["plant"]["rx_rejected_crc"]
        + plant["plant"]["rx_rejected_counter"],
        "rx_fifo_overruns": e["rx_fifo_overruns"],
        "tx_saturations": e["tx_saturations"],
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
        **target.option_values(values),
    }


def write_plot(cfg: RunConfig, target: Target, spec: BusSpec, rundir: Path) -> None:
    tr = load_trace(rundir)
    values = target.ecu.params.resolve(cfg.calibration_overrides(target))
    opts = ", ".join(f"{k} {v}" for k, v in target.option_values(values).items())
    title = (f"{target.name.upper()} {cfg.profile_csv or cfg.profile}, {cfg.mode}, "
             f"{cfg.interface}{', ' + opts if opts else ''}, seed {cfg.seed}")
    target.plot(tr, rundir / "plot.png", title, ecu_states(target, spec))


def write_timing_plot(cfg: RunConfig, rundir: Path) -> None:
    """``timing.png``: wake-up latency and period jitter histograms of both nodes (realtime)."""
    from hil.timing_plot import plot_timing

    reports = {role: read_report(rundir / f"{role}_report.json") for role in ("ecu", "plant")}
    title = (f"{cfg.target.upper()} realtime, {cfg.interface}, {cfg.duration_s:g} s, "
             f"--rt {cfg.rt}")
    plot_timing(reports, rundir / "timing.png", title)
