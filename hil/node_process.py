"""Entry point of the ECU and plant child processes: ``python -m hil.node_process ecu|plant DIR``.

Each child reads ``DIR/run_config.json``, opens its own python-can bus, runs its node and writes
its results into DIR. SIGTERM and SIGINT stop the loop; results and the frame log are still
written (the log is flushed on every exit path).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np

ROLES = ("ecu", "plant")


def _install_stop(stop: threading.Event) -> None:
    def handler(signum, frame):  # type: ignore[no-untyped-def]
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def main(argv: list[str]) -> int:
    role, rundir = argv[0], Path(argv[1])
    try:
        return _run(role, rundir)
    except Exception as exc:  # noqa: BLE001 - one line for the user; HIL_DEBUG=1 re-raises
        if os.environ.get("HIL_DEBUG"):
            raise
        print(f"error: {role} process: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


def _run(role: str, rundir: Path) -> int:
    from canlayer.transport import open_bus
    from hil.config import RunConfig
    from hil.nodes import run_ecu_node, run_plant_node
    from hil.processes import READY_LINE

    if role not in ROLES:
        print(f"error: unknown role {role!r} (one of {', '.join(ROLES)})", file=sys.stderr)
        return 2
    cfg = RunConfig.load(rundir)
    stop = threading.Event()
    _install_stop(stop)
    bus = open_bus(cfg.interface, cfg.channel)
    try:
        if role == "ecu":
            run_ecu_node(cfg, bus, stop, ready=lambda: print(READY_LINE, flush=True))
        else:
            setpoints = np.load(rundir / "setpoints.npy")
            run_plant_node(cfg, bus, stop, setpoints, progress=True)
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
