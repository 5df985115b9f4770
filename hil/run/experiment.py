"""``hil identify``: closed-loop identification experiments run through the real HIL.

A target's experiments (``hil/<t>/identify.py``) each give a per-tick setpoint profile and a
temporary calibration; :func:`run_experiment` runs them exactly as ``hil run`` runs a scenario
(``hil.run.runner.run``: the ECU and plant processes, lockstep by default, the same transports,
seed, calibration file, ``--set`` and ``--fault``), the setpoints travelling as the run's
``--profile-csv``, so every experiment can be re-run by hand from its own directory::

    hil run etb --profile-csv DIR/runs/spring/setpoint.csv --cal DIR/runs/spring/experiment.toml

and returns the trace. What was identified is written by :func:`write_results`: a JSON with
each value beside the plant's true value and the error in percent, and a calibration TOML the
ECU reads (``hil run TARGET --cal DIR/calibration.toml``).

Failures are :class:`RunError` lines: bad input exits 2 before anything runs; an experiment
whose run failed, whose ECU went to LIMP, or whose data cannot give the values (the plate did
not move, did not follow the experiment) is :class:`IdentifyFailed`, exit status 1.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import RunError
from hil.run.config import RunConfig
from hil.targets import DEFAULT_TARGET

Progress = Callable[[str], None]


class IdentifyFailed(RunError):
    """An identification that ran but cannot give its values (exit status 1)."""

    exit_status = 1


@dataclass
class IdentifyConfig:
    """What ``hil identify`` takes from the command line, shared by every experiment.

    ``cal`` holds a calibration file's values (``cal_file`` where they came from), ``sets``
    the ``--set`` values: each experiment's temporary calibration goes over the file, and
    ``--set`` over both (a user may so try another temporary servo). ``run_fields`` are passed
    to every experiment's :class:`RunConfig` unchanged (a plant parameter file, for one)."""

    target: str = DEFAULT_TARGET
    out: str = "out/identify"
    transport: str = "auto"
    mode: str = "lockstep"
    seed: int = 0
    cal: dict[str, Any] = field(default_factory=dict)
    cal_file: str | None = None
    sets: dict[str, Any] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)
    run_fields: dict[str, Any] = field(default_factory=dict)


def write_profile_csv(path: Path, t_s: np.ndarray, sp_pct: np.ndarray,
                      header: str = "t_s,setpoint_pct") -> None:
    """The setpoints as a ``--profile-csv`` file (``header``: the target's CSV header); at
    tick times the run reads them back exactly (``repr`` round-trips a float, and the run
    interpolates at the same times)."""
    lines = [header]
    lines += [f"{t!r},{v!r}" for t, v in zip(t_s.tolist(), sp_pct.tolist(), strict=True)]
    path.write_text("\n".join(lines) + "\n")


def run_experiment(icfg: IdentifyConfig, name: str, t_s: np.ndarray, sp_pct: np.ndarray,
                   overrides: Mapping[str, Any], columns: Sequence[str],
                   write_cal: Callable[[Path, Mapping[str, Any]], None] | None = None
                   ) -> dict[str, np.ndarray]:
    """Run one experiment through ``hil.run.runner.run`` in ``OUT/runs/NAME``; returns the trace
    columns asked for. The run's duration is the last setpoint's time plus one tick."""
    from hil.run.results import load_trace
    from hil.run.runner import run

    rundir = Path(icfg.out) / "runs" / name
    try:
        rundir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot use output directory {rundir}: {exc.strerror or exc}") from None
    from hil.targets import get_target

    csv = rundir / "setpoint.csv"
    write_profile_csv(csv, t_s, sp_pct, get_target(icfg.target).csv_header)
    cal = {**icfg.cal, **overrides}
    if write_cal is not None:
        write_cal(rundir / "experiment.toml", cal)
    n = int(round(float(t_s[-1]) * 1000.0)) + 1
    cfg = RunConfig(
        target=icfg.target, profile_csv=str(csv), duration_s=n / 1000.0, mode=icfg.mode,
        transport=icfg.transport, seed=icfg.seed, cal=cal, cal_file=icfg.cal_file,
        sets=dict(icfg.sets), faults=list(icfg.faults), out=str(rundir), plot=True,
        **icfg.run_fields,
    )
    try:
        metrics = run(cfg)
    except RunError as exc:
        if exc.exit_status == 2:
            raise
        raise type(exc)(f"identify {name}: {exc}") from None
    if metrics.get("limp_entered_ms") is None and metrics.get("final_state") != "RUN":
        dtcs = ", ".join(d["dtc"] for d in metrics.get("dtcs", [])) or "no DTC"
        raise IdentifyFailed(
            f"identify {name}: the ECU ended in {metrics.get('final_state')}, never in RUN "
            f"({dtcs}; no valid sensor or demand frames?): no data (run in {rundir}/)")
    if metrics.get("limp_entered_ms") is not None:
        dtcs = ", ".join(d["dtc"] for d in metrics.get("dtcs", [])) or "no DTC"
        raise IdentifyFailed(
            f"identify {name}: the ECU went to LIMP at {metrics['limp_entered_ms']} ms ({dtcs}); "
            f"the experiment's data are not usable (run in {rundir}/)")
    trace = load_trace(rundir)
    return {c: np.asarray(trace[c], dtype=np.float64) for c in columns}


def validate_runs(icfg: IdentifyConfig, durations_s: Mapping[str, float]) -> None:
    """Refuse bad input before anything runs, as ``hil run`` would for each experiment
    (transport, mode, seed, calibration and ``--set``, a fault's spec and time against the
    experiment's length), with one line naming the experiment where it matters."""
    from hil.run.config import validate

    for name, duration in durations_s.items():
        cfg = RunConfig(target=icfg.target, profile=None, duration_s=duration, mode=icfg.mode,
                        transport=icfg.transport, seed=icfg.seed, cal=dict(icfg.cal),
                        cal_file=icfg.cal_file, sets=dict(icfg.sets), faults=list(icfg.faults),
                        out=str(Path(icfg.out) / "runs" / name), plot=False, **icfg.run_fields)
        try:
            validate(cfg)
        except RunError as exc:
            if any(str(exc).startswith(f"--fault {f!r}") for f in icfg.faults):
                raise RunError(f"identify {name}: {exc}") from None
            raise


def error_pct(value: float, true: float) -> float | None:
    """(value - true) / |true| in percent; None where the true value is 0."""
    if true == 0 or not math.isfinite(value):
        return None
    return 100.0 * (value - true) / abs(true)


def entry(value: float, true: float | None, unit: str, how: str, **extra: Any) -> dict:
    """One identified value beside the plant's true value, for the JSON."""
    out = {"value": value, "true": true, "unit": unit,
           "error_pct": None if true is None else error_pct(value, true), "how": how}
    out.update(extra)
    return out


def write_json(path: Path, obj: object) -> None:
    path.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(repr(o))
