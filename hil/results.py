"""A run's results: ``metrics.json`` from the node reports and the trace, and ``plot.png``.

The generic part (timing, bus load, COM counters, ECU state and DTCs) is the same for every
target; the target adds its own metrics (``Target.metrics``) and draws its plot. ECU states are
named by the DBC's value table of the ECU's ``EcuState`` signal.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from canlayer.busload import bus_load_from_dbc
from canlayer.dbc import BusSpec
from canlayer.timebase import TICK_S
from hil.config import RunConfig, RunError
from hil.targets import Target


def load_trace(rundir: Path) -> dict[str, np.ndarray]:
    with np.load(rundir / "trace.npz") as z:
        return {k: z[k] for k in z.files}


def _read_json(path: Path) -> dict:
    if not path.exists():
        raise RunError(f"{path.name} missing: the {path.stem.split('_')[0]} process did not finish")
    return json.loads(path.read_text())


def ecu_states(target: Target, spec: BusSpec) -> dict[str, int]:
    """``{"INIT": 0, "RUN": 1, "LIMP": 2}`` from the DBC's value table of the ECU's state."""
    message, signal = target.ecu.status_state
    return {name: value for value, name in spec.choices(message, signal).items()}


def assemble_metrics(cfg: RunConfig, target: Target, spec: BusSpec, rundir: Path) -> dict:
    tr = load_trace(rundir)
    ecu = _read_json(rundir / "ecu_report.json")
    plant = _read_json(rundir / "plant_report.json")
    values = target.ecu.params.resolve(cfg.calibration_overrides(target))
    own = target.metrics(tr, values, ecu_states(target, spec))
    e, eloop, ploop = ecu["ecu"], ecu["loop"], plant["loop"]
    sim_s = plant["plant"]["ticks"] * TICK_S
    measured = plant.get("bus_load_measured") or {}
    dbc_load = bus_load_from_dbc(spec, lockstep=cfg.lockstep)
    return {
        **own,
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
        "frames_rejected_by_plant": plant["plant"]["command_rejected_crc"]
        + plant["plant"]["command_rejected_counter"],
        "rx_invalidations": e["rx_invalidations"],
        "sync_rejected": e["sync_rejected"],
        "rx_timeouts": e["rx_timeouts"],
        "rx_fifo_overruns": e["rx_fifo_overruns"],
        "tx_saturations": e["tx_saturations"],
        "width_checked": e["width_checked"],
        "width_violations": e["width_violations"],
        "final_state": e["final_state"],
        "dtcs": e["dtcs"],
        "limp_entered_ms": e["limp_entered_ms"],
        "ecu_stopped_at_ms": ploop.get("ecu_silent_at_tick"),
        "frames_logged": plant["frames_logged"],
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
