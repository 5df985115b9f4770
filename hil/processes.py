"""Child processes of a run: start, wait until ready, stop every one on any exit path.

With the ``unix`` or ``socketcan`` transport the ECU and the plant are separate OS processes
(``python -m hil.node_process ecu|plant RUNDIR``), each with its own python-can bus. Children are
started with ``PR_SET_PDEATHSIG`` so they die with the runner even if it is killed with SIGKILL;
:meth:`Children.terminate_all` sends SIGTERM, waits for each child to write its results and
its frame log, and kills what is left after ``CHILD_STOP_TIMEOUT_S``.
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
import time
from pathlib import Path

CHILD_READY_TIMEOUT_S = 30.0
CHILD_STOP_TIMEOUT_S = 10.0
READY_LINE = "READY"


class ChildError(Exception):
    """A child did not start (one line for the user)."""


def _pdeathsig() -> None:
    """Child pre-exec: get SIGTERM when the parent dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)
    except OSError:
        pass


class Children:
    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, role: str, rundir: Path) -> subprocess.Popen[str]:
        p = subprocess.Popen(
            [sys.executable, "-m", "hil.node_process", role, str(rundir)],
            stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
            preexec_fn=_pdeathsig,
        )
        self.procs[role] = p
        return p

    def wait_ready(self, role: str) -> None:
        """Block until ``role`` prints its ready line (ChildError if it ends or takes too long)."""
        p = self.procs[role]
        assert p.stdout is not None
        t_end = time.monotonic() + CHILD_READY_TIMEOUT_S
        line = ""
        while time.monotonic() < t_end:
            line = p.stdout.readline()
            if line.strip() == READY_LINE or line == "":
                break
        if line.strip() != READY_LINE:
            raise ChildError(f"{role} process failed to start (exit status {p.poll()})")

    def terminate_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + CHILD_STOP_TIMEOUT_S
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
