"""Child processes of a run: start, wait until both are ready, start them together, watch their
progress, and stop every one on any exit path.

With the ``unix`` or ``socketcan`` transport the ECU and the plant are separate OS processes
(``python -m hil.run.node_process ecu|plant RUNDIR``), each with its own python-can bus. The
protocol on their pipes: a child prints ``RT <json>`` (the real-time means in effect in it,
``hil.run.rt``) and ``READY`` once its node is built and its bus open, then
waits for ``GO <t0_ns>`` on stdin (``t0`` on the system-wide monotonic clock: the common start
of a realtime run); the plant then prints ``TICK <k>`` about four times a second, the heartbeat
the runner watches.

Children are started with ``PR_SET_PDEATHSIG`` (they die with the runner even if it is killed)
and with SIGINT ignored (a terminal's Ctrl-C goes to the whole process group; the runner alone
handles it and stops the children in order, so no child prints a traceback).
:meth:`Children.terminate_all` closes their stdin, sends SIGCONT (a stopped child could not act
on anything else) and SIGTERM, waits for each to write its results and frame log, and kills
what is left after ``CHILD_STOP_TIMEOUT_S``.
"""

from __future__ import annotations

import ctypes
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


def _ready_timeout_s(default: float = 30.0) -> float:
    """How long a child may take to print READY: ``HIL_CHILD_READY_TIMEOUT_S`` if it is a number
    of seconds (a software-emulated VM can take minutes to import numpy and cantools)."""
    try:
        value = float(os.environ.get("HIL_CHILD_READY_TIMEOUT_S", default))
    except ValueError:
        return default
    return value if value > 0 else default


CHILD_READY_TIMEOUT_S = _ready_timeout_s()
CHILD_STOP_TIMEOUT_S = 3.0
# A node process is one loop on one core: numpy's OpenBLAS worker thread would only compete
# with it, and mlockall (hil.run.rt) would lock its stack and its 64 MiB buffer (measured: 179 MiB
# resident after mlockall with it, 138 MiB without). The nodes do no linear algebra.
CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1"}
READY_LINE = "READY"
GO_WORD = "GO"
TICK_WORD = "TICK"
RT_WORD = "RT"
EXIT_WATCHDOG = 3  # the ECU's task watchdog ended the process


class ChildError(Exception):
    """A child did not start or misbehaved (one line for the user)."""


def child_setup() -> None:
    """Child pre-exec: SIGTERM when the parent dies (Linux PR_SET_PDEATHSIG); ignore SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)
    except OSError:
        pass


class _Lines:
    """Non-blocking line reader on a pipe (``select`` and a buffer, no Python-level buffering
    that would hide data from ``select``)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buf = b""
        self.eof = False

    def read(self, timeout: float) -> list[str]:
        if self.eof:
            return []
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout))
        if not ready:
            return []
        chunk = os.read(self.fd, 65536)
        if not chunk:
            self.eof = True
            return []
        self.buf += chunk
        *lines, self.buf = self.buf.split(b"\n")
        return [ln.decode(errors="replace").strip() for ln in lines]


def _json_or_none(text: str) -> dict | None:
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


class Children:
    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.lines: dict[str, _Lines] = {}
        self.last_tick = -1
        self.last_beat = time.monotonic()
        self.rt_means: dict[str, dict | None] = {}  # role: its RT line (what is in effect)

    def start(self, role: str, rundir: Path, name: str | None = None) -> subprocess.Popen[bytes]:
        """Start ``python -m hil.run.node_process ROLE RUNDIR``, known as ``name`` (default: the
        role; a run of several ECUs names each, e.g. ``ecu:winch``)."""
        p = subprocess.Popen(
            [sys.executable, "-m", "hil.run.node_process", role, str(rundir)],
            stdout=subprocess.PIPE, stdin=subprocess.PIPE, preexec_fn=child_setup,
            env={**CHILD_ENV, **os.environ},  # the user's own setting wins
        )
        key = name or role
        self.procs[key] = p
        assert p.stdout is not None
        self.lines[key] = _Lines(p.stdout.fileno())
        return p

    def wait_ready(self, role: str, stop: threading.Event | None = None) -> bool:
        """Block until ``role`` prints READY (True), or ``stop`` is set (False: a signal during
        start-up); ChildError if it ends or takes too long."""
        p = self.procs[role]
        t_end = time.monotonic() + CHILD_READY_TIMEOUT_S
        while time.monotonic() < t_end:
            if stop is not None and stop.is_set():
                return False
            for line in self.lines[role].read(0.1):
                word, _, value = line.partition(" ")
                if word == RT_WORD:
                    self.rt_means[role] = _json_or_none(value)
                if line == READY_LINE:
                    return True
            if self.lines[role].eof or p.poll() is not None:
                break
        status = p.poll()
        if status is None:
            raise ChildError(f"{role} process was not ready within {CHILD_READY_TIMEOUT_S:g} s "
                             "(HIL_CHILD_READY_TIMEOUT_S)")
        raise ChildError(f"{role} process failed to start (exit status {status})")

    def go(self, t0_ns: int) -> None:
        """Start every child at ``t0_ns`` (system-wide monotonic clock)."""
        for p in self.procs.values():
            assert p.stdin is not None
            try:
                p.stdin.write(f"{GO_WORD} {t0_ns}\n".encode())
                p.stdin.flush()
            except OSError:
                pass  # it died: the monitoring sees it
        self.last_beat = time.monotonic()

    def heartbeat(self, role: str, timeout: float) -> None:
        """Read ``role``'s heartbeat lines for up to ``timeout`` s (updates ``last_tick``)."""
        for line in self.lines[role].read(timeout):
            word, _, value = line.partition(" ")
            if word == TICK_WORD and value.isdigit():
                self.last_tick = int(value)
                self.last_beat = time.monotonic()

    def terminate_all(self) -> None:
        for p in self.procs.values():
            if p.stdin is not None:
                try:
                    p.stdin.close()
                except OSError:
                    pass
            if p.poll() is None:
                for sig in (signal.SIGCONT, signal.SIGTERM):
                    try:
                        p.send_signal(sig)
                    except ProcessLookupError:
                        pass
        deadline = time.monotonic() + CHILD_STOP_TIMEOUT_S
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdout is not None:
                p.stdout.close()
