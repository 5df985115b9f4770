"""``hil bench``: how fast the lockstep bench runs and how steady the realtime one ticks.

Two runs on the ``unix`` transport (ECU and plant as separate processes):

* a lockstep run of the ``track`` profile: realtime factor (simulated s per wall s), the ECU's
  1 ms task (``executive.tick()`` only) beside its full loop (receive + decode + tick + encode +
  send);
* a realtime run of the ``sine`` profile: deadline misses (ECU, plant), period jitter and
  wake-up latency of both, the realtime factor (should be ~1), with the real-time means
  (``--rt auto``: ``realtime``) and without them (``--rt off``: ``realtime_rt_off``); ``--rt``
  of ``hil bench`` picks one or both (default).

The project's targets are reported with a ``met`` flag each, never asserted: a slow or loaded
machine is a fact to record, not an error. Each bench run uses its own channel
(``bench-<pid>``) so that it never shares a bus with another run on the same host.
"""

from __future__ import annotations

import os
import platform
import sys
import time

from hil.config import RunConfig
from hil.runner import run

TARGET_LOCKSTEP_RT_FACTOR = 5.0  # lockstep on the unix transport, 2 cores
TARGET_TASK_1MS_MEDIAN_US = 100.0


def _log(text: str) -> None:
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


_COMMON_KEYS = ("transport", "channel", "simulated_s", "realtime_factor", "task_1ms_median_us",
                "loop_median_us", "interrupted")


_REALTIME_KEYS = ("rt", "rt_means", "deadline_misses_ecu", "deadline_misses_plant",
                  "missed_periods_ecu", "max_miss_run_ecu", "max_miss_run_plant",
                  "period_jitter_p50_us", "period_jitter_p99_us", "period_jitter_max_us",
                  "plant_period_jitter_p99_us", "period_jitter_max_us_plant",
                  "wakeup_latency_p99_us_ecu", "wakeup_latency_max_us_ecu",
                  "wakeup_latency_p99_us_plant", "wakeup_latency_max_us_plant")
BENCH_RT = {"both": ("auto", "off"), "auto": ("auto",), "off": ("off",)}


def _bench_run(profile: str, mode: str, duration_s: float, channel: str, out: str,
               keys: tuple[str, ...], rt: str = "auto") -> tuple[dict, dict]:
    """One bench run on the unix transport; returns (all metrics, the reported subset)."""
    _log(f"{mode}, profile {profile}, {duration_s:g} s simulated, unix transport ({channel})"
         + ("" if mode == "lockstep" else f", --rt {rt}"))
    cfg = RunConfig(profile=profile, duration_s=duration_s, mode=mode, transport="unix",
                    channel=channel, out=out, plot=False, rt=rt)
    t0 = time.monotonic()
    metrics = run(cfg)
    wall = time.monotonic() - t0
    _log(f"{mode} done: realtime factor {_fmt(metrics.get('realtime_factor'))}, "
         f"deadline misses {metrics.get('deadline_misses')}, "
         f"1 ms task median {_fmt(metrics.get('task_1ms_median_us'))} us, {wall:.1f} s wall")
    report = {"profile": profile, "wall_s": round(wall, 3), "out": out}
    report.update({k: metrics.get(k) for k in _COMMON_KEYS + keys})
    return metrics, report


def run_bench(duration_s: float = 10.0, realtime_duration_s: float = 60.0,
              out: str = "out/bench", rt: str = "both") -> dict:
    """Run the lockstep and the realtime benchmark (``rt``: with the real-time means, without
    them, or both); returns a JSON-ready dict."""
    channel = f"bench-{os.getpid()}"
    machine_before = _machine()
    ls, ls_report = _bench_run("track", "lockstep", duration_s, f"{channel}-ls",
                               f"{out}/lockstep", ("task_1ms_p99_us",))
    realtime = {}
    for mode in BENCH_RT[rt]:
        name = "realtime" if mode == "auto" else f"realtime_rt_{mode}"
        _, realtime[name] = _bench_run("sine", "realtime", realtime_duration_s,
                                       f"{channel}-{name}", f"{out}/{name}", _REALTIME_KEYS,
                                       rt=mode)

    rt_factor = ls.get("realtime_factor")
    task_med = ls.get("task_1ms_median_us")
    cores = os.cpu_count() or 0
    return {
        "lockstep": ls_report,
        **realtime,
        "machine": {**machine_before, "load_average_after": _loadavg()},
        "targets": {
            "lockstep_realtime_factor": {
                "target": f">= {TARGET_LOCKSTEP_RT_FACTOR:g} (unix transport, 2 cores)",
                "value": rt_factor,
                "met": rt_factor is not None and rt_factor >= TARGET_LOCKSTEP_RT_FACTOR,
                "cores": cores,
            },
            "task_1ms_median_us": {
                "target": f"<= {TARGET_TASK_1MS_MEDIAN_US:g}",
                "value": task_med,
                "met": task_med is not None and task_med <= TARGET_TASK_1MS_MEDIAN_US,
            },
        },
    }


def _fmt(v: object) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)
