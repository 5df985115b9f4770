"""Regenerate the golden lockstep traces (only on purpose; say why in the commit message).

    python tools/regen_golden.py            # every golden trace
    python tools/regen_golden.py adaptive   # one of them, by its name in GOLDENS or
                                            # SYSTEM_GOLDENS (tests/goldens.py)
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from goldens import GOLDEN_DIR, GOLDENS, SYSTEM_GOLDENS  # noqa: E402

from hil.run.config import RunConfig  # noqa: E402
from hil.run.runner import run  # noqa: E402


def main(names: list[str]) -> None:
    from hil.run.system import SystemConfig, run_system

    for name in names or [*GOLDENS, *SYSTEM_GOLDENS]:
        with tempfile.TemporaryDirectory() as tmp:
            if name in SYSTEM_GOLDENS:
                file, kw = SYSTEM_GOLDENS[name]
                run_system(SystemConfig(transport="virtual", channel="golden", out=tmp,
                                        plot=False, **kw))
            else:
                file, kw = GOLDENS[name]
                run(RunConfig(transport="virtual", channel="golden", out=tmp, plot=False, **kw))
            shutil.copy(Path(tmp) / "frames.log", GOLDEN_DIR / file)
        print(f"wrote {GOLDEN_DIR / file}")


if __name__ == "__main__":
    main(sys.argv[1:])
