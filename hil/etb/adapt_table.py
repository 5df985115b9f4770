"""The online friction estimation's results table (issue 8's "Done means"), printed as Markdown.

Each row is a lockstep run in this process without a bus (``hil.run.inprocess``: the frames of a
``virtual`` lockstep run), seed 3:

* ``zero``: adaptive compensation from zero friction and preload knowledge against the
  compensator given the plant's true parameters (``stribeck``), on sine, staircase and track:
  the convergence time of each estimate (the first time after which it stays within 10 % of
  the true value to the end) and the RMS error after ``--from`` seconds;
* ``wear``: a wear fault at ``T`` = 20 s (``friction-scale:1.5``, ``preload-scale:1.5``,
  ``friction-drift:1.5/100`` over a 120 s run), adaptive (starting from the calibration's
  values, as a vehicle would) against the fixed compensator calibrated for the old plant: the
  re-convergence time after ``T`` and the RMS error in the last 10 s against the 10 s before
  ``T``.

    python -m hil.etb.adapt_table [--jobs 2] [--only zero|wear]
"""

from __future__ import annotations

import argparse
from multiprocessing import Pool

import numpy as np

from hil.etb.adapt_metrics import adapt_metrics
from hil.run.inprocess import build, run_loop
from hil.targets import get_target
from plant_emulator.faults import parse_fault
from plant_emulator.trace import ArrayTrace

TARGET = get_target("etb")
SEED = 3
NAMES = ("fc", "ic")  # adapt_metrics' estimates: Coulomb friction, preload
ZERO = (("sine", 30.0), ("staircase", 40.0), ("track", 60.0))
FAULT_AT_S = 20.0
WEAR = (("friction-scale:1.5", 60.0), ("preload-scale:1.5", 60.0),
        ("friction-drift:1.5/100", 120.0))


def simulate(profile: str, duration_s: float, sets: dict, faults: list[str]) -> dict:
    ecu, plant = build(TARGET, profile, duration_s, SEED, sets,
                       faults=[parse_fault(f, TARGET.fault_kinds) for f in faults])
    run_loop(ecu, plant)
    return plant.truncated_trace()


def converged_after(tr: dict, t0_s: float) -> list[float | None]:
    """Per estimate, seconds after ``t0_s`` from which it stays within 10 % of the true value
    (``metrics.json``'s ``adapt_*_converged_s``, counted from ``t0_s``); None: never."""
    m = adapt_metrics(ArrayTrace(tr), {"adapt_enable": 1})
    conv = [m[f"adapt_{n}_converged_s"] for n in NAMES]
    return [None if c is None else max(0.0, c - t0_s) for c in conv]


def rms(tr: dict, a_s: float, b_s: float) -> float:
    t = tr["t_ms"]
    sel = (t >= a_s * 1000) & (t < b_s * 1000)
    e = tr["setpoint_pct"][sel] - tr["pos_pct"][sel]
    return float(np.sqrt(np.mean(e * e)))


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "never" if x is None else format(x, spec)


def zero_row(args: tuple[str, float, float]) -> str:
    profile, duration, from_s = args
    ad = simulate(profile, duration, {"friction_mode": "adaptive", "adapt_init": "zero"}, [])
    tru = simulate(profile, duration, {"friction_mode": "stribeck"}, [])
    conv = converged_after(ad, 0.0)
    ra, rt = rms(ad, from_s, duration), rms(tru, from_s, duration)
    return (f"| {profile} {duration:g} s | {_fmt(conv[0])} | {_fmt(conv[1])} | {ra:.3f} | "
            f"{rt:.3f} | {ra / rt:.3f} |")


def wear_row(args: tuple[str, float]) -> str:
    fault, duration = args
    spec = f"{fault}@{FAULT_AT_S:g}"
    cells = []
    for mode in ("adaptive", "stribeck"):
        tr = simulate("sine", duration, {"friction_mode": mode}, [spec])
        before = rms(tr, FAULT_AT_S - 10, FAULT_AT_S)
        after = rms(tr, duration - 10, duration)
        cells.append((before, after))
        if mode == "adaptive":
            conv = converged_after(tr, FAULT_AT_S)
    (ab, aa), (fb, fa) = cells
    return (f"| {spec}, sine {duration:g} s | {_fmt(conv[0])} | {_fmt(conv[1])} | "
            f"{ab:.3f} -> {aa:.3f} ({aa / ab:.2f}) | {fb:.3f} -> {fa:.3f} ({fa / fb:.2f}) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", choices=("zero", "wear"))
    ap.add_argument("--from", dest="from_s", type=float, default=20.0,
                    help="zero rows: RMS from this time on (s, default 20)")
    a = ap.parse_args()
    with Pool(a.jobs) as pool:
        if a.only in (None, "zero"):
            print("| zero knowledge, adaptive | Fc converged s | Ic converged s | RMS adaptive % "
                  "| RMS true-parameter % | ratio |")
            print("|---|---|---|---|---|---|")
            for row in pool.imap(zero_row, [(p, d, a.from_s) for p, d in ZERO]):
                print(row, flush=True)
        if a.only in (None, "wear"):
            print()
            print(f"| wear at T = {FAULT_AT_S:g} s | Fc re-converged s after T | Ic re-converged "
                  "s after T | RMS % adaptive, 10 s before T -> last 10 s (ratio) | RMS % fixed "
                  "compensator (ratio) |")
            print("|---|---|---|---|---|")
            for row in pool.imap(wear_row, WEAR):
                print(row, flush=True)


if __name__ == "__main__":
    main()
