"""``hil bench``: how fast the lockstep bench runs and how steady the realtime one ticks.

The bench is made of parts, each a :class:`BenchPart`: the host's own floor (``host_floor``,
:mod:`hil.bench.hostfloor`: a bare 1 ms loop on each node's CPU with the same real-time means,
no work, for the realtime duration: its lateness, stalls over 500 us, lost periods, and the
stalls that hit both CPUs at once: the machine, not the bench) is the platform's; the targets
add theirs (``Target.bench``: ``hil/<t>/bench.py``, its ``PARTS``), e.g. the throttle's
lockstep speed and realtime jitter and the winch's tick cost. ``hil bench`` runs every part
(``--only all``), ``--only NAME`` one part and the parts it needs.

The project's targets are reported with a ``met`` flag each, never asserted: a slow or loaded
machine is a fact to record, not an error. Each bench run uses its own channel
(``bench-<pid>``) so that it never shares a bus with another run on the same host.
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from hil.run.config import RunConfig
from hil.run.runner import run

TARGET_RT_P99_JITTER_US = 100.0
TARGET_RT_MAX_JITTER_US = 500.0
BENCH_RT = {"both": ("auto", "off"), "auto": ("auto",), "off": ("off",)}
COMMON_KEYS = ("transport", "channel", "simulated_s", "realtime_factor", "task_1ms_median_us",
               "loop_median_us", "interrupted")
REALTIME_KEYS = ("rt", "rt_means", "deadline_misses_ecu", "deadline_misses_plant",
                 "missed_periods_ecu", "max_miss_run_ecu", "max_miss_run_plant",
                 "period_jitter_p50_us", "period_jitter_p99_us", "period_jitter_max_us",
                 "plant_period_jitter_p99_us", "period_jitter_max_us_plant",
                 "wakeup_latency_p99_us_ecu", "wakeup_latency_max_us_ecu",
                 "wakeup_latency_p99_us_plant", "wakeup_latency_max_us_plant")


@dataclass(frozen=True)
class BenchContext:
    """What every part gets: the lockstep and realtime run lengths, the output folder, the
    ``--rt`` choice, the bench's own channel prefix and the targets' own bench options."""

    duration_s: float = 10.0
    realtime_duration_s: float = 60.0
    out: str = "out/bench"
    rt: str = "both"
    channel: str = field(default_factory=lambda: f"bench-{os.getpid()}")
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class BenchPart:
    """One part of ``hil bench``: ``run(ctx)`` returns its sections of the JSON and its
    targets; ``needs``: parts that run before it when it runs alone (``--only``); ``order``:
    its place in ``--only all``."""

    name: str
    run: Callable[[BenchContext], tuple[dict, dict]]
    order: int
    needs: tuple[str, ...] = ()


@dataclass(frozen=True)
class BenchOption:
    """A target's own ``hil bench`` option (``--FLAG``, a number of seconds > 0)."""

    flag: str
    dest: str
    default: float
    help: str


def log(text: str) -> None:
    print(f"bench: {text}", file=sys.stderr, flush=True)


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "load_average": _loadavg(),
    }


def bench_run(profile: str, mode: str, duration_s: float, channel: str, out: str,
               keys: tuple[str, ...], rt: str = "auto", transport: str = "unix",
               sets: dict[str, str] | None = None, target: str | None = None
              ) -> tuple[dict, dict]:
    """One bench run (``sets``: calibration values, as ``--set``); returns (all metrics, the
    reported subset)."""
    from hil.targets import DEFAULT_TARGET

    target = target or DEFAULT_TARGET
    log(f"{target} {mode}, profile {profile}, {duration_s:g} s simulated, {transport} "
         "transport "
         f"({channel})" + ("" if mode == "lockstep" else f", --rt {rt}")
         + "".join(f", {k}={v}" for k, v in (sets or {}).items()))
    cfg = RunConfig(target=target, profile=profile, duration_s=duration_s, mode=mode,
                    transport=transport,
                    channel=channel, out=out, plot=False, rt=rt, sets=dict(sets or {}))
    t0 = time.monotonic()
    metrics = run(cfg)
    wall = time.monotonic() - t0
    log(f"{mode} done: realtime factor {fmt(metrics.get('realtime_factor'))}, "
         f"deadline misses {metrics.get('deadline_misses')}, "
         f"1 ms task median {fmt(metrics.get('task_1ms_median_us'))} us, {wall:.1f} s wall")
    report = {"profile": profile, "wall_s": round(wall, 3), "out": out}
    report.update({k: metrics.get(k) for k in COMMON_KEYS + keys})
    return metrics, report


def check(text: str, value: float | int | None, ok: Callable[[float], bool]) -> dict:
    return {"target": text, "value": value, "met": value is not None and bool(ok(value))}


def fmt(v: object) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def _host_floor(ctx: BenchContext) -> tuple[dict, dict]:
    from hil.bench.hostfloor import host_floor

    log(f"host floor: a bare 1 ms loop per node CPU, {ctx.realtime_duration_s:g} s")
    floor = host_floor(ctx.realtime_duration_s)
    log(f"host floor done: periods lost ecu {floor['ecu']['periods_lost']}, plant "
        f"{floor['plant']['periods_lost']}; stalls on both CPUs at once "
        f"{floor['coincident_stalls']}")
    return {"host_floor": floor}, {"host_floor_periods_lost_ecu_cpu": check(
        "== 0 (a bare loop on the ECU's CPU, the same means: the floor under the ECU's "
        "misses)", floor["ecu"]["periods_lost"], lambda v: v == 0)}


HOST_FLOOR = BenchPart("host-floor", _host_floor, order=30)


def realtime_targets(r: Mapping) -> dict:
    """The realtime targets of a run with the real-time means (a target's realtime part)."""
    return {
        "realtime_deadline_misses_ecu": check("== 0", r.get("deadline_misses_ecu"),
                                              lambda v: v == 0),
        "realtime_period_jitter_p99_us": check(f"<= {TARGET_RT_P99_JITTER_US:g}",
                                               r.get("period_jitter_p99_us"),
                                               lambda v: v <= TARGET_RT_P99_JITTER_US),
        "realtime_period_jitter_max_us": check(f"<= {TARGET_RT_MAX_JITTER_US:g}",
                                               r.get("period_jitter_max_us"),
                                               lambda v: v <= TARGET_RT_MAX_JITTER_US),
    }


def parts(targets: Mapping[str, Any] | None = None) -> dict[str, BenchPart]:
    """Every part: the platform's and the targets' (``Target.bench``), in ``--only all``
    order."""
    if targets is None:
        from hil.targets import registry

        targets = registry()
    found = [HOST_FLOOR]
    for t in targets.values():
        if t.bench is not None:
            found += importlib.import_module(t.bench).PARTS
    return {p.name: p for p in sorted(found, key=lambda p: p.order)}


def options(targets: Mapping[str, Any]) -> list[BenchOption]:
    """The targets' own ``hil bench`` options."""
    return [o for t in targets.values() if t.bench is not None
            for o in getattr(importlib.import_module(t.bench), "OPTIONS", ())]


def run_bench(ctx: BenchContext, only: str = "all",
              targets: Mapping[str, Any] | None = None) -> dict:
    """Run every part (``only="all"``) or one part and the parts it needs; returns the
    JSON-ready sections, the machine (with the load before and after) and the targets."""
    every = parts(targets)
    if only == "all":
        chosen = list(every.values())
    else:
        part = every[only]
        chosen = [every[n] for n in part.needs] + [part]
    machine_before = _machine()
    out: dict = {}
    checks: dict = {}
    for part in chosen:
        sections, targets_met = part.run(ctx)
        out.update(sections)
        checks.update(targets_met)
    return {**out, "machine": {**machine_before, "load_average_after": _loadavg()},
            "targets": checks}
