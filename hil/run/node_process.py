"""Entry point of the ECU and plant child processes:
``python -m hil.run.node_process ecu|plant DIR``.

Each child reads ``DIR/run_config.json``, opens its own python-can bus, builds its node, prints
``READY``, waits for ``GO <t0_ns>`` on stdin, runs and writes its results into DIR (see
``hil.run.processes`` for the protocol). In realtime mode (unless ``--rt off``) it applies its
real-time means (``hil.run.rt``) just before READY, once every import is done and the node is
built, and prints what is in effect as one ``RT <json>`` line before READY. SIGTERM stops the
loop; the results and the frame log are still written. Exit status: 0 done, 1 the node's loop
ended with an error, 2 bad invocation, 3 the ECU's task watchdog fired.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

ROLES = ("ecu", "plant", "plant-group")


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ROLES:
        print(f"error: usage: python -m hil.run.node_process {'|'.join(ROLES)} RUNDIR",
              file=sys.stderr)
        return 2
    role, rundir = argv[0], Path(argv[1])
    stop = threading.Event()

    def handler(signum, frame):  # type: ignore[no-untyped-def]
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, handler)  # run by hand; under the runner SIGINT stays
        # ignored (a terminal's Ctrl-C reaches the whole group; the runner stops us in order)
    try:
        return _run(role, rundir, stop)
    except Exception as exc:  # noqa: BLE001 - one line for the user; HIL_DEBUG=1 re-raises
        if os.environ.get("HIL_DEBUG"):
            raise
        print(f"error: {role} process: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


def _run(role: str, rundir: Path, stop: threading.Event) -> int:
    import json

    from canlayer.transport import open_bus
    from hil.run import rt
    from hil.run.config import RunConfig, setpoints_for
    from hil.run.nodes import progress_printer, run_ecu_node, run_plant_node
    from hil.run.processes import EXIT_WATCHDOG, GO_WORD, READY_LINE, RT_WORD, TICK_WORD

    if role == "plant-group":  # the plants of a run of several targets (hil.run.system)
        from hil.run.system import SystemConfig

        cfg = SystemConfig.load(rundir).member_config_first()
    else:
        cfg = RunConfig.load(rundir)
    bus = open_bus(cfg.interface, cfg.channel, fd=cfg.fd)

    runner_gone = [False]

    def tell(line: str) -> None:
        """A line to the runner. A runner that is gone (killed: its pipe closed) stops the
        node, which still writes its report and trace; it must not die of the broken pipe."""
        if runner_gone[0]:
            return
        try:
            print(line, flush=True)
        except (BrokenPipeError, OSError):
            runner_gone[0] = True
            stop.set()

    def ready() -> None:
        tell(READY_LINE)

    def rt_apply() -> rt.RtMeans:
        means = rt.apply(role) if cfg.rt_wanted else rt.RtMeans()
        tell(f"{RT_WORD} {json.dumps(means.as_dict())}")
        return means

    def start() -> int:
        """Wait for the runner's GO (EOF: the runner went away or stops us)."""
        word, _, value = sys.stdin.readline().partition(" ")
        if word != GO_WORD:
            stop.set()
            return time.monotonic_ns()
        return int(value)

    try:
        if role == "plant-group":  # the plants of a run of several targets (hil.run.system)
            from hil.run.system import SystemConfig, run_plant_group_node

            sc = SystemConfig.load(rundir)
            n = round(sc.duration_s * 1000)
            show = progress_printer()

            def progress_group(k: int, n_: int) -> None:
                tell(f"{TICK_WORD} {k}")
                show(k, n_)

            report = run_plant_group_node(sc, bus, stop, start, ready, progress_group,
                                          lambda: tell(f"{TICK_WORD} {n}"), rt_apply)
        elif role == "ecu":
            report = run_ecu_node(cfg, bus, stop, start, ready,
                                  after_watchdog=lambda: os._exit(EXIT_WATCHDOG),
                                  rt_apply=rt_apply)
        else:
            setpoints = setpoints_for(cfg, cfg.get_target())
            show = progress_printer()
            ticks = [0]  # the last tick reported

            def progress(k: int, n: int) -> None:
                ticks[0] = k
                tell(f"{TICK_WORD} {k}")
                if not runner_gone[0]:
                    try:
                        show(k, n)
                    except OSError:
                        runner_gone[0] = True

            def alive() -> None:  # the runner's stall watch counts any heartbeat
                tell(f"{TICK_WORD} {ticks[0]}")

            report = run_plant_node(cfg, bus, stop, start, setpoints, ready, progress, alive,
                                    rt_apply)
    finally:
        bus.shutdown()
    return 1 if report.get("error") else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
