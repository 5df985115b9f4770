"""The throttle's parts of ``hil bench``.

* ``lockstep``: a lockstep run of the ``track`` profile on the ``unix`` transport (ECU and
  plant as separate processes): realtime factor (simulated s per wall s), the ECU's 1 ms task
  (``executive.tick()`` only, median and p99) beside its full loop (receive + decode + tick +
  encode + send); the same run on ``virtual`` (both nodes in one process); the unix run again
  with the online friction estimator off (``lockstep_estimator_off``) and with it driving the
  compensator from zero knowledge (``lockstep_adaptive``), the adaptation's cost; where a
  lockstep tick's time goes (:mod:`hil.etb.profile`, nodes in one thread, no bus): the
  compute bound and its parts (firmware tick, adapters, plant, codec, ``can.Message``, frame
  log), and what the unix run spends beyond it (the transport: system calls, wake-ups, the
  other process);
* ``realtime``: a realtime run of the ``sine`` profile: deadline misses (ECU, plant), period
  jitter and wake-up latency of both, the realtime factor (should be ~1), with the real-time
  means (``--rt auto``: ``realtime``) and without them (``--rt off``: ``realtime_rt_off``);
  ``--rt`` of ``hil bench`` picks one or both (default). Alone (``--only realtime``) it runs
  after the host's floor.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from canlayer.framelog import FrameLog
from hil.bench.benchmark import (
    BENCH_RT,
    REALTIME_KEYS,
    BenchContext,
    BenchPart,
    bench_run,
    check,
    log,
    realtime_targets,
)

TARGET = "etb"
TARGET_LOCKSTEP_RT_FACTOR = 15.0  # lockstep, unix transport, two processes
TARGET_LOCKSTEP_VIRTUAL_RT_FACTOR = 30.0  # lockstep, virtual, one process
TARGET_ADAPT_TASK_1MS_MEDIAN_US = 100.0  # the 1 ms task with the adaptation on
TARGET_ADAPT_LOCKSTEP_RT_FACTOR = 5.0  # lockstep on unix with the adaptation on
TARGET_TASK_1MS_MEDIAN_US = 50.0  # 5 % of the period
BREAKDOWN_S = 2.0  # simulated seconds of the in-process breakdown


def lockstep(ctx: BenchContext) -> tuple[dict, dict]:
    channel, out, duration_s = ctx.channel, ctx.out, ctx.duration_s
    ls, ls_report = bench_run("track", "lockstep", duration_s, f"{channel}-ls",
                              f"{out}/lockstep", ("task_1ms_p99_us",), target=TARGET)
    lv, lv_report = bench_run("track", "lockstep", duration_s, f"{channel}-lv",
                              f"{out}/lockstep_virtual", ("task_1ms_p99_us",),
                              transport="virtual", target=TARGET)
    # the online friction estimation's cost, estimator off and driving the compensator
    adapt = {}
    for name, sets in (("estimator_off", {"adapt_enable": "0"}),
                       ("adaptive", {"friction_mode": "adaptive", "adapt_init": "zero"})):
        _, adapt[name] = bench_run("track", "lockstep", duration_s, f"{channel}-{name}",
                                   f"{out}/lockstep_{name}", ("task_1ms_p99_us",), sets=sets,
                                   target=TARGET)
    breakdown = _breakdown(ls, lv)
    task_med = ls.get("task_1ms_median_us")
    targets = {
        "lockstep_realtime_factor": check(f">= {TARGET_LOCKSTEP_RT_FACTOR:g} (unix, two "
                                          "processes)", ls.get("realtime_factor"),
                                          lambda v: v >= TARGET_LOCKSTEP_RT_FACTOR),
        "lockstep_virtual_realtime_factor": check(
            f">= {TARGET_LOCKSTEP_VIRTUAL_RT_FACTOR:g} (virtual, one process)",
            lv.get("realtime_factor"), lambda v: v >= TARGET_LOCKSTEP_VIRTUAL_RT_FACTOR),
        "task_1ms_median_us": check(f"<= {TARGET_TASK_1MS_MEDIAN_US:g}", task_med,
                                    lambda v: v <= TARGET_TASK_1MS_MEDIAN_US),
        "adaptive_task_1ms_median_us": check(
            f"<= {TARGET_ADAPT_TASK_1MS_MEDIAN_US:g} (adaptation on)",
            adapt["adaptive"].get("task_1ms_median_us"),
            lambda v: v <= TARGET_ADAPT_TASK_1MS_MEDIAN_US),
        "adaptive_lockstep_realtime_factor": check(
            f">= {TARGET_ADAPT_LOCKSTEP_RT_FACTOR:g} (adaptation on, unix)",
            adapt["adaptive"].get("realtime_factor"),
            lambda v: v >= TARGET_ADAPT_LOCKSTEP_RT_FACTOR),
    }
    return {"lockstep": ls_report, "lockstep_virtual": lv_report,
            "lockstep_estimator_off": adapt["estimator_off"],
            "lockstep_adaptive": adapt["adaptive"], "breakdown": breakdown}, targets


def realtime(ctx: BenchContext) -> tuple[dict, dict]:
    """The throttle's realtime run with the real-time means (``realtime``) and/or without
    them (``realtime_rt_off``), as ``ctx.rt`` says."""
    runs = {}
    for mode in BENCH_RT[ctx.rt]:
        name = "realtime" if mode == "auto" else f"realtime_rt_{mode}"
        _, runs[name] = bench_run("sine", "realtime", ctx.realtime_duration_s,
                                  f"{ctx.channel}-{name}", f"{ctx.out}/{name}", REALTIME_KEYS,
                                  rt=mode, target=TARGET)
    return runs, (realtime_targets(runs["realtime"]) if "realtime" in runs else {})


def _breakdown(lockstep: dict, virtual: dict | None = None) -> dict:
    """The in-process split (:mod:`hil.etb.profile`) and what the unix and the virtual lockstep
    runs spent beyond the in-process compute bound (transport and scheduling), in us per
    simulated tick."""
    from hil.etb.profile import clean_pass, split_pass

    log(f"breakdown: {BREAKDOWN_S:g} s of track in one thread, no bus")
    clean_us = clean_pass("track", BREAKDOWN_S, 3, framelog=True)
    with tempfile.TemporaryDirectory() as tmp:
        frames = FrameLog(Path(tmp) / "frames.log", "bench", True)
        split = split_pass("track", BREAKDOWN_S, frames)
        frames.close()
    parts = {k: round(v["us_per_tick"], 2) for k, v in split.items()}
    factor = lockstep.get("realtime_factor")
    unix_us = 1000.0 / factor if factor else None
    v_factor = (virtual or {}).get("realtime_factor")
    virtual_us = 1000.0 / v_factor if v_factor else None
    return {
        "in_process_us_per_tick": round(clean_us, 2),
        "in_process_realtime_factor": round(1000.0 / clean_us, 2),
        "parts_us_per_tick": parts,
        "unix_us_per_tick": round(unix_us, 2) if unix_us else None,
        "transport_and_scheduling_us_per_tick": (round(unix_us - clean_us, 2) if unix_us
                                                 else None),
        "virtual_us_per_tick": round(virtual_us, 2) if virtual_us else None,
        "virtual_transport_us_per_tick": (round(virtual_us - clean_us, 2) if virtual_us
                                          else None),
    }


PARTS = (BenchPart("lockstep", lockstep, order=10),
         BenchPart("realtime", realtime, order=40, needs=("host-floor",)))
