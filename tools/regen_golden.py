"""Regenerate the golden lockstep trace (only on purpose; say why in the commit message).

    python tools/regen_golden.py
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from hil.config import RunConfig
from hil.runner import run

GOLDEN = Path(__file__).resolve().parents[1] / "tests" / "golden" / "etb_staircase_seed7.log"


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run(RunConfig(profile="staircase", duration_s=1.2, seed=7, transport="virtual",
                      channel="golden", out=tmp, plot=False))
        shutil.copy(Path(tmp) / "frames.log", GOLDEN)
    print(f"wrote {GOLDEN}")


if __name__ == "__main__":
    main()
