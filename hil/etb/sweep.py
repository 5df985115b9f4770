"""Sweep calibration overrides over a grid and print the acceptance numbers as a table.

Each grid point runs, in this process and without a bus (the lockstep loop of
``tools/profile_lockstep.py``, which gives the same frames as a ``virtual`` lockstep run):

* ``step`` 1.5 s, seeds 0 and 5: 10-90 % rise time of the 10 -> 80 % step against 1.5 x
  the time-optimal bound, overshoot, steady-state error, final state and DTCs;
* with ``--full``: ``sine`` and ``staircase`` 5 s, seed 3, compensation off / coulomb /
  stribeck: RMS error ratios to ``off`` (limit 0.5), the longest stick with compensation
  (limit 20 ms) and the uncompensated sine's stick (must exceed 100 ms).

The last column is the smallest margin, each criterion scaled by its limit (1 - value/limit),
and the criterion it belongs to. Rows are sorted by it, best first.

    python -m hil.etb.sweep shaper_acc_pct_s2=30000,40000 shaper_dec_pct_s2=40000,50000
    python -m hil.etb.sweep --full --jobs 2 pos_bandwidth_hz=8,10,12
"""

from __future__ import annotations

import argparse
import itertools
import sys
from multiprocessing import Pool

from firmware.common.states import STATE_RUN
from hil.etb.tracking import compute_metrics
from hil.run.inprocess import build, run_loop
from hil.targets import get_target
from plant_emulator.etb.time_optimal import time_optimal_step

TARGET = get_target("etb")


def simulate(profile: str, duration_s: float, seed: int, compensation: str,
             sets: dict[str, float]) -> dict:
    """One lockstep run without a bus; returns metrics plus ``final_state`` and ``dtc_mask``."""
    ov: dict[str, object] = dict(sets)
    ov.setdefault("friction_mode", compensation)
    ecu, plant = build(TARGET, profile, duration_s, seed, ov)
    run_loop(ecu, plant)
    tr = plant.truncated_trace()
    out = compute_metrics(tr["t_ms"], tr["setpoint_pct"], tr["pos_pct"],
                          tr["ecu_state"] == STATE_RUN)
    out["final_state"] = int(tr["ecu_state"][-1])
    out["dtc_mask"] = ecu.app.dtc.mask
    return out


def evaluate(sets: dict[str, float], full: bool) -> dict[str, float]:
    r: dict[str, float] = {}
    bound = time_optimal_step(duty_limit=sets.get("duty_max", 0.9))["rise_time_ms"]
    ok = True
    steps = [simulate("step", 1.5, s, "stribeck", sets) for s in (0, 5)]
    r["rise_ms"] = max(m["rise_time_ms"] for m in steps)
    r["ratio"] = r["rise_ms"] / bound
    r["os_pct"] = max(m["overshoot_pct"] for m in steps)
    r["sse_pct"] = max(m["steady_state_error_pct"] for m in steps)
    ok = all(m["final_state"] == STATE_RUN and m["dtc_mask"] == 0 for m in steps)
    margins = {"rise": 1 - r["ratio"] / 1.5, "os": 1 - r["os_pct"] / 5.0,
               "sse": 1 - r["sse_pct"] / 0.2}
    if full:
        sticks = []
        for prof in ("sine", "staircase"):
            m = {c: simulate(prof, 5.0, 3, c, sets) for c in ("off", "coulomb", "stribeck")}
            for c in ("coulomb", "stribeck"):
                r[f"{prof}_{c[0]}"] = m[c]["rms_error_pct"] / m["off"]["rms_error_pct"]
                sticks.append(m[c]["max_stick_ms"])
            margins[prof] = 1 - max(r[f"{prof}_c"], r[f"{prof}_s"]) / 0.5
            if prof == "sine":
                r["off_stick_ms"] = m["off"]["max_stick_ms"]
        r["stick_ms"] = max(sticks)
        margins["stick"] = 1 - r["stick_ms"] / 20.0
        margins["off_stick"] = (r["off_stick_ms"] - 100.0) / 100.0
    worst = min(margins, key=margins.__getitem__)
    r["min_margin"] = margins[worst]
    r["worst"] = worst  # type: ignore[assignment]
    r["ok"] = ok  # type: ignore[assignment]
    return r


def _job(args: tuple[dict[str, float], bool]) -> tuple[dict[str, float], dict[str, float]]:
    return args[0], evaluate(*args)


def parse_grid(items: list[str]) -> dict[str, list[float]]:
    grid: dict[str, list[float]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep:
            raise SystemExit(f"error: bad grid axis {item!r}: expected NAME=V1,V2,...")
        grid[name] = [float(v) for v in values.split(",")]
    return grid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("axes", nargs="*", help="NAME=V1,V2,... (calibration parameter and values)")
    ap.add_argument("--full", action="store_true", help="also sine and staircase (slower)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    args = ap.parse_args(argv)
    grid = parse_grid(args.axes)
    names = list(grid)
    points = [dict(zip(names, v, strict=True)) for v in itertools.product(*grid.values())]
    work = [(p, args.full) for p in points]
    if args.jobs > 1:
        with Pool(args.jobs) as pool:
            rows = pool.map(_job, work, chunksize=1)
    else:
        rows = [_job(w) for w in work]
    rows.sort(key=lambda row: -row[1]["min_margin"])
    cols = ["rise_ms", "ratio", "os_pct", "sse_pct"]
    if args.full:
        cols += ["sine_c", "sine_s", "staircase_c", "staircase_s", "stick_ms", "off_stick_ms"]
    print(" ".join(f"{n[:18]:>18s}" for n in names) + " " + " ".join(f"{c:>11s}" for c in cols)
          + "  min_margin (criterion)")
    for p, r in rows:
        flag = "" if r["ok"] else "  NOT RUN/DTC"
        print(" ".join(f"{p[n]:18g}" for n in names) + " "
              + " ".join(f"{r[c]:11.3f}" for c in cols)
              + f"  {r['min_margin']:.3f} ({r['worst']}){flag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
