"""The winch's parts of ``hil bench``.

* ``winch-tick``: the winch's firmware tick with the PID and with the MPC (``winch_tick_us``,
  :func:`winch_tick_cost`): in this process, a real ``WinchApp`` on the winch's bus with the
  plant's real frames (``hil.run.inprocess``, the ``testcase`` heave), ``executive.tick()``
  timed (``hil.bench.tickcost``) on the ticks in RUN. The MPC's ticks that ran a solve (one in
  ten) are apart from the rest. ``hil bench --only winch-tick`` runs this part alone, in
  seconds;
* ``winch-realtime``: the winch in real time, PID against MPC (``winch_realtime``: the test
  case for the realtime duration with each controller, the real-time means on, ECU deadline
  misses and jitter side by side, the MPC's solve and its heave prediction included).
"""

from __future__ import annotations

from firmware.common.states import STATE_RUN
from hil.bench.benchmark import (
    REALTIME_KEYS,
    BenchContext,
    BenchOption,
    BenchPart,
    bench_run,
    check,
    log,
)
from hil.bench.tickcost import TickTimer, quantiles

TARGET = "winch"
TARGET_WINCH_SOLVE_TICK_P99_US = 1000.0  # a tick that solves must end within its 1 ms period
WINCH_TICK_S = 30.0  # simulated seconds of the winch's tick cost, per controller (the heave
# prediction's first transform is at 12.8 s: its ticks are in the last 17 s)
OPTIONS = (BenchOption("--winch-duration", "winch_duration_s", WINCH_TICK_S,
                       "simulated s of the winch's tick cost, per controller (default 30: the "
                       "heave prediction runs from 12.8 s on)"),)


def winch_tick_cost(duration_s: float = WINCH_TICK_S, profile: str = "testcase") -> dict:
    """The winch ECU's firmware tick (``executive.tick()``, us) with the PID and with the MPC:
    ``duration_s`` of ``profile`` each, in one thread with the plant and no bus
    (``hil.run.inprocess``: the plant's frames, the ECU's COM), the ticks in RUN only.
    ``{"pid": {median, p99, max, mean, ticks}, "mpc": {median, p99, max (the ticks without a
    solve), solve_tick_median, solve_tick_p99, solve_tick_max, solves, mean (every tick, solves
    included: the CPU share), ticks, and for the ticks whose 100 ms task ran the heave prediction
    predict_tick_* (without a solve) and solve_predict_tick_* (with one)}}``."""
    from hil.run.inprocess import build, run_loop
    from hil.targets import get_target
    from hil.winch.mpc_check import SolveWatch, ran_prediction

    target = get_target(TARGET)
    out: dict = {"profile": profile, "simulated_s": duration_s}
    for controller in ("pid", "mpc"):
        log(f"winch tick cost: {controller}, {duration_s:g} s of {profile} in one thread")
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
        _, rec[controller] = bench_run("testcase", "realtime", duration_s,
                                        f"{channel}-winch-{controller}",
                                        f"{out}/winch_realtime_{controller}", REALTIME_KEYS,
                                        sets={"winch_controller": controller}, target=TARGET)
    pid, mpc = (rec[c].get("deadline_misses_ecu") for c in ("pid", "mpc"))
    rec["mpc_misses_le_pid"] = None if pid is None or mpc is None else mpc <= pid
    return rec


def _tick(ctx: BenchContext) -> tuple[dict, dict]:
    winch = winch_tick_cost(ctx.options.get("winch_duration_s", WINCH_TICK_S))
    return {"winch_tick_us": winch}, {"winch_mpc_solve_tick_p99_us": check(
        f"<= {TARGET_WINCH_SOLVE_TICK_P99_US:g} (the winch's 1 ms tick with an MPC solve, "
        "in-process)", winch["mpc"]["solve_tick_p99"],
        lambda v: v <= TARGET_WINCH_SOLVE_TICK_P99_US)}


def _realtime(ctx: BenchContext) -> tuple[dict, dict]:
    wrt = winch_realtime(ctx.realtime_duration_s, ctx.channel, ctx.out)
    return {"winch_realtime": wrt}, {"winch_realtime_mpc_misses_le_pid": check(
        "the MPC's ECU deadline misses <= the PID's", wrt["mpc_misses_le_pid"],
        lambda v: bool(v))}


PARTS = (BenchPart("winch-tick", _tick, order=20),
         BenchPart("winch-realtime", _realtime, order=50))
