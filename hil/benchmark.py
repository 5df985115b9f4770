"""``hil bench``: how fast the lockstep bench runs and how steady the realtime one ticks.

* a lockstep run of the ``track`` profile on the ``unix`` transport (ECU and plant as separate
  processes): realtime factor (simulated s per wall s), the ECU's 1 ms task
  (``executive.tick()`` only, median and p99) beside its full loop (receive + decode + tick +
  encode + send); the same run on ``virtual`` (both nodes in one process); the unix run again
  with the online friction estimator off (``lockstep_estimator_off``) and with it driving the
  compensator from zero knowledge (``lockstep_adaptive``), the cost of issue 8's adaptation;
* where a lockstep tick's time goes (:mod:`hil.profile`, nodes in one thread, no bus): the
  compute bound and its parts (firmware tick, adapters, plant, codec, ``can.Message``, frame
  log), and what the unix run spends beyond it (the transport: system calls, wake-ups, the
  other process);
* a realtime run of the ``sine`` profile: deadline misses (ECU, plant), period jitter and
  wake-up latency of both, the realtime factor (should be ~1), with the real-time means
  (``--rt auto``: ``realtime``) and without them (``--rt off``: ``realtime_rt_off``); ``--rt``
  of ``hil bench`` picks one or both (default);
* the host's own floor (``host_floor``, :mod:`hil.hostfloor`): a bare 1 ms loop on each node's
  CPU with the same real-time means, no work, for the realtime duration: its lateness, stalls
  over 500 us, lost periods, and the stalls that hit both CPUs at once (the machine, not the
  bench); ``hil bench --only host-floor`` runs this part alone, ``--only realtime`` this part
  and the realtime runs;
* the winch's firmware tick with the PID and with the MPC (``winch_tick_us``,
  :func:`winch_tick_cost`): in this process, a real ``WinchApp`` on the winch's bus with the
  plant's real frames (``hil.inprocess``, the ``testcase`` heave), ``executive.tick()`` timed
  (``hil.tickcost``) on the ticks in RUN. The MPC's ticks that ran a solve (one in ten) are
  apart from the rest. ``hil bench --only winch-tick`` runs this part alone, in seconds;
* the winch in real time, PID against MPC (``winch_realtime``: the test case for the realtime
  duration with each controller, the real-time means on, ECU deadline misses and jitter side
  by side, the MPC's solve and its heave prediction included); ``hil bench --only
  winch-realtime`` runs this part alone.

The project's targets are reported with a ``met`` flag each, never asserted: a slow or loaded
machine is a fact to record, not an error. Each bench run uses its own channel
(``bench-<pid>``) so that it never shares a bus with another run on the same host.
"""

from __future__ import annotations

import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from canlayer.framelog import FrameLog
from firmware.common.states import STATE_RUN
from hil.config import RunConfig
from hil.runner import run
from hil.tickcost import TickTimer, quantiles

# issue 7's targets, on this 2-core host
TARGET_LOCKSTEP_RT_FACTOR = 15.0  # lockstep, unix transport, two processes
TARGET_LOCKSTEP_VIRTUAL_RT_FACTOR = 30.0  # lockstep, virtual, one process
TARGET_ADAPT_TASK_1MS_MEDIAN_US = 100.0  # issue 8: the 1 ms task with the adaptation on
TARGET_ADAPT_LOCKSTEP_RT_FACTOR = 5.0  # issue 8: lockstep on unix with the adaptation on
TARGET_TASK_1MS_MEDIAN_US = 50.0  # 5 % of the period
TARGET_RT_P99_JITTER_US = 100.0
TARGET_RT_MAX_JITTER_US = 500.0
TARGET_WINCH_SOLVE_TICK_P99_US = 1000.0  # a tick that solves must end within its 1 ms period
BREAKDOWN_S = 2.0  # simulated seconds of the in-process breakdown
WINCH_TICK_S = 30.0  # simulated seconds of the winch's tick cost, per controller (the heave
# prediction's first transform is at 12.8 s: its ticks are in the last 17 s)
BENCH_ONLY = ("all", "winch-tick", "winch-realtime", "realtime", "host-floor")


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
               keys: tuple[str, ...], rt: str = "auto", transport: str = "unix",
               sets: dict[str, str] | None = None, target: str = "etb") -> tuple[dict, dict]:
    """One bench run (``sets``: calibration values, as ``--set``); returns (all metrics, the
    reported subset)."""
    _log(f"{target} {mode}, profile {profile}, {duration_s:g} s simulated, {transport} "
         "transport "
         f"({channel})" + ("" if mode == "lockstep" else f", --rt {rt}")
         + "".join(f", {k}={v}" for k, v in (sets or {}).items()))
    cfg = RunConfig(target=target, profile=profile, duration_s=duration_s, mode=mode,
                    transport=transport,
                    channel=channel, out=out, plot=False, rt=rt, sets=dict(sets or {}))
    t0 = time.monotonic()
    metrics = run(cfg)
    wall = time.monotonic() - t0
    _log(f"{mode} done: realtime factor {_fmt(metrics.get('realtime_factor'))}, "
         f"deadline misses {metrics.get('deadline_misses')}, "
         f"1 ms task median {_fmt(metrics.get('task_1ms_median_us'))} us, {wall:.1f} s wall")
    report = {"profile": profile, "wall_s": round(wall, 3), "out": out}
    report.update({k: metrics.get(k) for k in _COMMON_KEYS + keys})
    return metrics, report


def winch_tick_cost(duration_s: float = WINCH_TICK_S, profile: str = "testcase") -> dict:
    """The winch ECU's firmware tick (``executive.tick()``, us) with the PID and with the MPC:
    ``duration_s`` of ``profile`` each, in one thread with the plant and no bus
    (``hil.inprocess``: the plant's frames, the ECU's COM), the ticks in RUN only.
    ``{"pid": {median, p99, max, mean, ticks}, "mpc": {median, p99, max (the ticks without a
    solve), solve_tick_median, solve_tick_p99, solve_tick_max, solves, mean (every tick, solves
    included: the CPU share), ticks, and for the ticks whose 100 ms task ran the heave prediction
    predict_tick_* (without a solve) and solve_predict_tick_* (with one)}}``."""
    from hil.inprocess import build, run_loop
    from hil.targets import get_target
    from hil.winch.mpc_check import SolveWatch, ran_prediction

    target = get_target("winch")
    out: dict = {"profile": profile, "simulated_s": duration_s}
    for controller in ("pid", "mpc"):
        _log(f"winch tick cost: {controller}, {duration_s:g} s of {profile} in one thread")
        ecu, plant = build(target, profile, duration_s,
                           overrides={"winch_controller": controller})
        solved = SolveWatch()

        def bucket(ecu=ecu, solved=solved) -> str | None:  # type: ignore[no-untyped-def]
            app = ecu.app
            solve = solved(app)
            if app.ecu_state != STATE_RUN:
                return None
            predict = ran_prediction(app, ecu.tick_count)
            return {(True, True): "solve+predict", (True, False): "solve",
                    (False, True): "predict"}.get((bool(solve), bool(predict)), "tick")

        with TickTimer(ecu.executive, "tick", bucket) as timer:
            run_loop(ecu, plant)
        ticks = timer.us.get("tick", [])
        every = [us for b in timer.us.values() for us in b]
        q = quantiles(ticks)
        rec = {"median": q["median"], "p99": q["p99"], "max": q["max"],
               "mean": quantiles(every)["mean"], "ticks": len(every)}
        if controller == "mpc":
            solves = timer.us.get("solve", []) + timer.us.get("solve+predict", [])
            qs = quantiles(solves)
            rec.update({"solve_tick_median": qs["median"], "solve_tick_p99": qs["p99"],
                        "solve_tick_max": qs["max"], "solves": qs["n"]})
            for name, key in (("predict", "predict_tick"), ("solve+predict",
                                                            "solve_predict_tick")):
                qp = quantiles(timer.us.get(name, []))
                rec.update({f"{key}_median": qp["median"], f"{key}_p99": qp["p99"],
                            f"{key}_max": qp["max"], f"{key}s": qp["n"]})
        out[controller] = rec
    return out


def winch_realtime(duration_s: float, channel: str, out: str) -> dict:
    """The winch in real time with the PID, then with the MPC (its solve every 10 ms and its
    heave prediction in the 100 ms task), the real-time means on: each run's misses and
    jitter, and ``mpc_misses_le_pid`` (the issue's condition; one pair on a shared host, so
    the load before and after is in ``machine``)."""
    rec: dict = {}
    for controller in ("pid", "mpc"):
        _, rec[controller] = _bench_run("testcase", "realtime", duration_s,
                                        f"{channel}-winch-{controller}",
                                        f"{out}/winch_realtime_{controller}", _REALTIME_KEYS,
                                        sets={"winch_controller": controller}, target="winch")
    pid, mpc = (rec[c].get("deadline_misses_ecu") for c in ("pid", "mpc"))
    rec["mpc_misses_le_pid"] = None if pid is None or mpc is None else mpc <= pid
    return rec


def _misses_target(wrt: dict) -> dict:
    return _target("the MPC's ECU deadline misses <= the PID's", wrt["mpc_misses_le_pid"],
                   lambda v: bool(v))


def _winch_target(winch: dict) -> dict:
    return _target(f"<= {TARGET_WINCH_SOLVE_TICK_P99_US:g} (the winch's 1 ms tick with an MPC "
                   "solve, in-process)", winch["mpc"]["solve_tick_p99"],
                   lambda v: v <= TARGET_WINCH_SOLVE_TICK_P99_US)


def run_bench(duration_s: float = 10.0, realtime_duration_s: float = 60.0,
              out: str = "out/bench", rt: str = "both", only: str = "all",
              winch_duration_s: float = WINCH_TICK_S) -> dict:
    """Run the lockstep and the realtime benchmark (``rt``: with the real-time means, without
    them, or both) and the winch's tick cost (``winch_duration_s`` per controller); ``only=
    "winch-tick"`` runs the last alone. Returns a JSON-ready dict."""
    if only == "winch-realtime":
        machine_before = _machine()
        wrt = winch_realtime(realtime_duration_s, f"bench-{os.getpid()}", out)
        return {"winch_realtime": wrt,
                "machine": {**machine_before, "load_average_after": _loadavg()},
                "targets": {"winch_realtime_mpc_misses_le_pid": _misses_target(wrt)}}
    if only in ("realtime", "host-floor"):
        machine_before = _machine()
        rec = {"host_floor": _host_floor(realtime_duration_s)}
        if only == "realtime":
            rec.update(_realtime_runs(realtime_duration_s, rt, f"bench-{os.getpid()}", out))
        return {**rec, "machine": {**machine_before, "load_average_after": _loadavg()},
                "targets": _realtime_targets(rec)}
    if only == "winch-tick":
        machine_before = _machine()
        winch = winch_tick_cost(winch_duration_s)
        return {"winch_tick_us": winch,
                "machine": {**machine_before, "load_average_after": _loadavg()},
                "targets": {"winch_mpc_solve_tick_p99_us": _winch_target(winch)}}
    channel = f"bench-{os.getpid()}"
    machine_before = _machine()
    ls, ls_report = _bench_run("track", "lockstep", duration_s, f"{channel}-ls",
                               f"{out}/lockstep", ("task_1ms_p99_us",))
    lv, lv_report = _bench_run("track", "lockstep", duration_s, f"{channel}-lv",
                               f"{out}/lockstep_virtual", ("task_1ms_p99_us",),
                               transport="virtual")
    # issue 8: the online friction estimation's cost, estimator off and driving the compensator
    adapt = {}
    for name, sets in (("estimator_off", {"adapt_enable": "0"}),
                       ("adaptive", {"friction_mode": "adaptive", "adapt_init": "zero"})):
        _, adapt[name] = _bench_run("track", "lockstep", duration_s, f"{channel}-{name}",
                                    f"{out}/lockstep_{name}", ("task_1ms_p99_us",), sets=sets)
    breakdown = _breakdown(ls, lv)
    winch = winch_tick_cost(winch_duration_s)
    floor = _host_floor(realtime_duration_s)
    realtime = _realtime_runs(realtime_duration_s, rt, channel, out)

    rt_factor = ls.get("realtime_factor")
    task_med = ls.get("task_1ms_median_us")
    targets = {
        "lockstep_realtime_factor": _target(f">= {TARGET_LOCKSTEP_RT_FACTOR:g} (unix, two "
                                            "processes)", rt_factor,
                                            lambda v: v >= TARGET_LOCKSTEP_RT_FACTOR),
        "lockstep_virtual_realtime_factor": _target(
            f">= {TARGET_LOCKSTEP_VIRTUAL_RT_FACTOR:g} (virtual, one process)",
            lv.get("realtime_factor"), lambda v: v >= TARGET_LOCKSTEP_VIRTUAL_RT_FACTOR),
        "task_1ms_median_us": _target(f"<= {TARGET_TASK_1MS_MEDIAN_US:g}", task_med,
                                      lambda v: v <= TARGET_TASK_1MS_MEDIAN_US),
        "adaptive_task_1ms_median_us": _target(
            f"<= {TARGET_ADAPT_TASK_1MS_MEDIAN_US:g} (issue 8: adaptation on)",
            adapt["adaptive"].get("task_1ms_median_us"),
            lambda v: v <= TARGET_ADAPT_TASK_1MS_MEDIAN_US),
        "adaptive_lockstep_realtime_factor": _target(
            f">= {TARGET_ADAPT_LOCKSTEP_RT_FACTOR:g} (issue 8: adaptation on, unix)",
            adapt["adaptive"].get("realtime_factor"),
            lambda v: v >= TARGET_ADAPT_LOCKSTEP_RT_FACTOR),
    }
    targets["winch_mpc_solve_tick_p99_us"] = _winch_target(winch)
    wrt = winch_realtime(realtime_duration_s, channel, out)
    targets["winch_realtime_mpc_misses_le_pid"] = _misses_target(wrt)
    targets.update(_realtime_targets({"host_floor": floor, **realtime}))
    return {
        "lockstep": ls_report,
        "lockstep_virtual": lv_report,
        "lockstep_estimator_off": adapt["estimator_off"],
        "lockstep_adaptive": adapt["adaptive"],
        "breakdown": breakdown,
        "winch_tick_us": winch,
        "host_floor": floor,
        **realtime,
        "winch_realtime": wrt,
        "machine": {**machine_before, "load_average_after": _loadavg()},
        "targets": targets,
    }


def _host_floor(duration_s: float) -> dict:
    from hil.hostfloor import host_floor

    _log(f"host floor: a bare 1 ms loop per node CPU, {duration_s:g} s")
    floor = host_floor(duration_s)
    _log(f"host floor done: periods lost ecu {floor['ecu']['periods_lost']}, plant "
         f"{floor['plant']['periods_lost']}; stalls on both CPUs at once "
         f"{floor['coincident_stalls']}")
    return floor


def _realtime_runs(duration_s: float, rt: str, channel: str, out: str) -> dict:
    """The throttle's realtime run with the real-time means (``realtime``) and/or without
    them (``realtime_rt_off``), as ``rt`` says."""
    realtime = {}
    for mode in BENCH_RT[rt]:
        name = "realtime" if mode == "auto" else f"realtime_rt_{mode}"
        _, realtime[name] = _bench_run("sine", "realtime", duration_s, f"{channel}-{name}",
                                       f"{out}/{name}", _REALTIME_KEYS, rt=mode)
    return realtime


def _realtime_targets(rec: dict) -> dict:
    """Issue 7's realtime targets on the run with the means, and the host floor's lost
    periods beside them (a node cannot lose fewer than a bare loop on its CPU)."""
    targets = {}
    floor = rec.get("host_floor")
    if floor:
        targets["host_floor_periods_lost_ecu_cpu"] = _target(
            "== 0 (a bare loop on the ECU's CPU, the same means: the floor under the ECU's "
            "misses)", floor["ecu"]["periods_lost"], lambda v: v == 0)
    r = rec.get("realtime")
    if r:
        targets["realtime_deadline_misses_ecu"] = _target("== 0", r.get("deadline_misses_ecu"),
                                                          lambda v: v == 0)
        targets["realtime_period_jitter_p99_us"] = _target(
            f"<= {TARGET_RT_P99_JITTER_US:g}", r.get("period_jitter_p99_us"),
            lambda v: v <= TARGET_RT_P99_JITTER_US)
        targets["realtime_period_jitter_max_us"] = _target(
            f"<= {TARGET_RT_MAX_JITTER_US:g}", r.get("period_jitter_max_us"),
            lambda v: v <= TARGET_RT_MAX_JITTER_US)
    return targets


def _target(text: str, value: float | int | None, ok: Callable[[float], bool]) -> dict:
    return {"target": text, "value": value, "met": value is not None and bool(ok(value))}


def _breakdown(lockstep: dict, virtual: dict | None = None) -> dict:
    """The in-process split (:mod:`hil.profile`) and what the unix and the virtual lockstep
    runs spent beyond the in-process compute bound (transport and scheduling), in us per
    simulated tick."""
    from hil.profile import clean_pass, split_pass

    _log(f"breakdown: {BREAKDOWN_S:g} s of track in one thread, no bus")
    clean_us = clean_pass("track", BREAKDOWN_S, 3, framelog=True)
    with tempfile.TemporaryDirectory() as tmp:
        log = FrameLog(Path(tmp) / "frames.log", "bench", True)
        split = split_pass("track", BREAKDOWN_S, log)
        log.close()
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


def _fmt(v: object) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)
