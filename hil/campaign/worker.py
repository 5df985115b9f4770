"""One campaign scenario in a process of its own: ``python -m hil.campaign.worker DIR``.

Reads ``DIR/scenario.json`` (a :class:`hil.run.config.RunConfig`), runs it with
:func:`hil.run.runner.run` into DIR (``metrics.json`` and the rest), or, for a replay scenario
(``"replay"``), replays its log into a lone ECU (``hil.logs.replay``: ``replay.json``,
``replayed.log``, the summary as ``metrics.json``), and exits as ``hil run`` does:
0 done, 1 the run failed (one ``error:`` line on stderr), 2 bad input, 130 interrupted
(SIGTERM: the runner stops its nodes and writes the partial results). Anything else raised is
a crash: a traceback on stderr and exit status 1.

``HIL_CAMPAIGN_TEST_HOOK=NAME=hang[,NAME=crash,...]`` (tests only) makes the scenario called
NAME hang before its run (sleeping forever), raise after its run (``crash``) or die by SIGKILL
(``die``), so the campaign's timeout and crash handling can be tested deterministically.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

HOOK_ENV = "HIL_CAMPAIGN_TEST_HOOK"


def _hook(name: str) -> str | None:
    for item in os.environ.get(HOOK_ENV, "").split(","):
        who, _, what = item.partition("=")
        if who and who == name:
            return what
    return None


def main(argv: list[str]) -> int:
    from hil.errors import RunError
    from hil.run.config import RunConfig
    from hil.run.runner import run

    rundir = Path(argv[0])
    spec = json.loads((rundir / "scenario.json").read_text())
    cfg = RunConfig(**spec["config"])
    hook = _hook(spec["name"])
    if hook == "hang":
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        while True:
            time.sleep(3600)
    if hook == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    try:
        if spec.get("replay"):
            _replay(spec["replay"], rundir)
        else:
            run(cfg)
    except KeyboardInterrupt:
        return 130
    except RunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_status
    if hook == "crash":
        raise RuntimeError(f"test hook: scenario {spec['name']} crashed after its run")
    return 0


def _replay(r: dict, rundir: Path) -> None:
    """A replay scenario: ``hil.logs.replay`` into DIR (replay.json, replayed.log); its summary
    keys are the scenario's metrics (``metrics.json``), which the verdicts judge."""
    from hil.logs.replay import ReplayInput, replay

    inp = ReplayInput(target=r["target"], sets=r["sets"], options=r["options"],
                      signal_tol=r["signal_tol"])
    result = replay(r["log"], inp, rundir)
    metrics = {**result["summary"], "dtcs": result["ecu"]["dtcs"],
               "final_state": result["ecu"]["final_state"]}
    (rundir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")


def _interrupt(signum, frame):  # type: ignore[no-untyped-def]
    raise KeyboardInterrupt  # SIGTERM before the run has its own handlers


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _interrupt)
    sys.exit(main(sys.argv[1:]))
