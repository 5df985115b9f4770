"""The winch's tracking results, PID and MPC, beside the paper's (issues 9 and 11), as Markdown.

Each row is a real HIL run (``hil.runner.run``: ECU and plant on the bus, lockstep, the given
transport) of 80 s, the paper's record length; the metric is the paper's, the standard
deviation of the tracking error after the initial transient (``track_err_std_cm``, from 10 s,
``hil.winch.metrics``). Rows: the paper's PID with every correction (dither, dead-band and
gain correction), the MPC with the same corrections, then the PID with the dither off, the
gain correction off, and both corrections off (the valve as it is), on the test case and the
benchmark-like record (``hil.winch.profiles``).

    python tools/winch_table.py [--transport virtual|unix] [--out out/winch_table]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.config import RunConfig  # noqa: E402
from hil.runner import run  # noqa: E402
from hil.winch.metrics import PAPER_MPC_STD_CM, PAPER_PID_STD_CM  # noqa: E402

DURATION_S = 80.0
PROFILES = ("testcase", "benchmark")
VARIANTS = (
    ("PID, dither + dead-band + gain correction", {}),
    ("MPC (winch_controller=mpc), the same corrections", {"winch_controller": "mpc"}),
    ("dither off", {"dither_enable": "0"}),
    ("gain correction off", {"gain_correction_enable": "0"}),
    ("dead-band and gain correction off (linearize_enable=0)", {"linearize_enable": "0"}),
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--transport", default="virtual")
    ap.add_argument("--out", default="out/winch_table")
    args = ap.parse_args(argv)
    rows = []
    for label, sets in VARIANTS:
        cells = []
        for profile in PROFILES:
            out = Path(args.out) / f"{profile}_{len(rows)}"
            cfg = RunConfig(target="winch", profile=profile, duration_s=DURATION_S,
                            transport=args.transport, sets=dict(sets), out=str(out), plot=True)
            m = run(cfg)
            cells.append(m["track_err_std_cm"])
            print(f"  {label}, {profile}: {m['track_err_std_cm']:.2f} cm ({out}/)",
                  file=sys.stderr, flush=True)
        rows.append((label, cells))
    print("| tracking error std, cm (80 s, from 10 s) | test case | benchmark-like |")
    print("|---|---|---|")
    for label, (tc, bm) in rows:
        print(f"| {label} | {tc:.2f} | {bm:.2f} |")
    print(f"| paper, PID (experiment) | {PAPER_PID_STD_CM['testcase']:.2f} | "
          f"{PAPER_PID_STD_CM['benchmark']:.2f} |")
    print(f"| paper, MPC (experiment) | {PAPER_MPC_STD_CM['testcase']:.2f} | "
          f"{PAPER_MPC_STD_CM['benchmark']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
