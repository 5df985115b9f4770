"""``hil bench``: how fast the lockstep bench runs and how steady the realtime one ticks.

Two runs on the ``unix`` transport (ECU and plant as separate processes):

* a lockstep run of the ``track`` profile: realtime factor (simulated s per wall s), the ECU's
  1 ms task (``executive.tick()`` only) beside its full loop (receive + decode + tick + encode +
  send);
* a realtime run of the ``sine`` profile: deadline misses (ECU, plant), the ECU's period jitter
  and the realtime factor (should be ~1).

The project's targets are reported with a ``met`` flag each, never asserted: a slow or loaded
machine is a fact to record, not an error. Each bench run uses its own channel
(``bench-<pid>``) so that it never shares a bus with another run on the same host.
"""

from __future__ import annotations

import os
import platform
import sys
import time

from hil.runner import RunConfig, run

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


def _timed_run(cfg: RunConfig) -> tuple[dict, float]:
    t0 = time.monotonic()
    metrics = run(cfg)
    return metrics, time.monotonic() - t0


def run_bench(duration_s: float = 10.0, realtime_duration_s: float = 60.0,
              out: str = "out/bench") -> dict:
    """Run the lockstep and the realtime benchmark; returns a JSON-ready dict."""
    channel = f"bench-{os.getpid()}"
    machine_before = _machine()

    _log(f"lockstep, profile track, {duration_s:g} s simulated, unix transport ({channel})")
    ls_cfg = RunConfig(profile="track", duration_s=duration_s, mode="lockstep",
                       transport="unix", channel=f"{channel}-ls", out=f"{out}/lockstep",
                       plot=False)
    ls, ls_wall = _timed_run(ls_cfg)
    _log(f"lockstep done: realtime factor {_fmt(ls.get('realtime_factor'))}, "
         f"1 ms task median {_fmt(ls.get('task_1ms_median_us'))} us, "
         f"{ls_wall:.1f} s wall")

    _log(f"realtime, profile sine, {realtime_duration_s:g} s, unix transport ({channel})")
    rt_cfg = RunConfig(profile="sine", duration_s=realtime_duration_s, mode="realtime",
                       transport="unix", channel=f"{channel}-rt", out=f"{out}/realtime",
                       plot=False)
    rt, rt_wall = _timed_run(rt_cfg)
    _log(f"realtime done: deadline misses {rt.get('deadline_misses')}, "
         f"jitter p99 {_fmt(rt.get('period_jitter_p99_us'))} us, {rt_wall:.1f} s wall")

    rt_factor = ls.get("realtime_factor")
    task_med = ls.get("task_1ms_median_us")
    cores = os.cpu_count() or 0
    return {
        "lockstep": {
            "profile": "track",
            "transport": ls.get("transport"),
            "channel": ls.get("channel"),
            "simulated_s": ls.get("simulated_s"),
            "wall_s": round(ls_wall, 3),
            "realtime_factor": rt_factor,
            "task_1ms_median_us": task_med,
            "task_1ms_p99_us": ls.get("task_1ms_p99_us"),
            "loop_median_us": ls.get("loop_median_us"),
            "interrupted": ls.get("interrupted"),
            "out": ls_cfg.out,
        },
        "realtime": {
            "profile": "sine",
            "transport": rt.get("transport"),
            "channel": rt.get("channel"),
            "simulated_s": rt.get("simulated_s"),
            "wall_s": round(rt_wall, 3),
            "realtime_factor": rt.get("realtime_factor"),
            "deadline_misses_ecu": rt.get("deadline_misses_ecu"),
            "deadline_misses_plant": rt.get("deadline_misses_plant"),
            "period_jitter_p50_us": rt.get("period_jitter_p50_us"),
            "period_jitter_p99_us": rt.get("period_jitter_p99_us"),
            "period_jitter_max_us": rt.get("period_jitter_max_us"),
            "plant_period_jitter_p99_us": rt.get("plant_period_jitter_p99_us"),
            "task_1ms_median_us": rt.get("task_1ms_median_us"),
            "loop_median_us": rt.get("loop_median_us"),
            "interrupted": rt.get("interrupted"),
            "out": rt_cfg.out,
        },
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
