"""A run's memory does not grow with its duration: the trace streams to disk in chunks, the bus
load is metered per window and the setpoints are generated in chunks, so a 60 s lockstep run
peaks where a 10 s one does (each process: runner, ECU, plant). Before, the plant grew by about
0.3 MB per simulated second and the runner held every setpoint of the run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from clihelp import REPO, env

GROWTH_LIMIT_MB = 4.0  # 50 s more at the old 0.3 MB/s would be 15 MB in the plant alone

_MEASURED = """
import resource, runpy, sys
sys.argv = ["hil"] + sys.argv[1:]
try:
    runpy.run_module("hil.cli", run_name="__main__")
except SystemExit as exc:
    code = exc.code
print("RUNNER_PEAK_MB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
sys.exit(code)
"""


def _peaks(tmp: Path, duration_s: float) -> dict[str, float]:
    out = tmp / f"d{duration_s:g}"
    # HIL_FXP_CHECK=0: the width-checked mode is a test of widths, not of memory (and 6x slower)
    r = subprocess.run([sys.executable, "-c", _MEASURED, "run", "etb", "--profile", "track",
                        "--duration", str(duration_s), "--transport", "unix", "--out", str(out)],
                       cwd=REPO, env=env(tmp, HIL_FXP_CHECK="0"), capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    runner = float(r.stdout.split("RUNNER_PEAK_MB")[1].split()[0])
    return {"runner": runner, "ecu": m["peak_rss_mb_ecu"], "plant": m["peak_rss_mb_plant"]}


def test_memory_does_not_grow_from_10_to_60_s(tmp_path: Path) -> None:
    short, long = _peaks(tmp_path, 10.0), _peaks(tmp_path, 60.0)
    for role in short:
        assert long[role] - short[role] < GROWTH_LIMIT_MB, (role, short, long)
