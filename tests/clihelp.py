"""Running ``hil`` as a user does: a subprocess, its children, what it leaves behind."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# candump -L: "(seconds) channel ID#DATA", plus python-can's " T"/" R" direction flag
CANDUMP_LINE = re.compile(
    r"\(\d+\.\d{6}\) \S+ [0-9A-F]{3}(?:[0-9A-F]{5})?#(?:R|[0-9A-F]*)(?: [TR])?")


def env(tmp_path: Path, **extra: str) -> dict[str, str]:
    e = dict(os.environ, HIL_CAN_DIR=str(tmp_path / "can"))
    e.update(extra)
    return e


def hil(*args: str, env: dict | None = None, timeout: float = 120,
        cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env=env)


def start_hil(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hil.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def node_processes(mentioning: str) -> list[int]:
    """Node processes (``hil.run.node_process``) whose command line mentions ``mentioning`` (a
    run's folder): what a run must not leave behind."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes()
            except OSError:
                continue
            if b"hil.run.node_process" in cmd and mentioning.encode() in cmd:
                pids.append(int(p.name))
    return pids


def children_of(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def role_of(pid: int) -> str | None:
    """``ecu`` or ``plant`` for a node child (from its command line)."""
    try:
        args = (Path(f"/proc/{pid}") / "cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    if b"hil.run.node_process" in args:
        return args[args.index(b"hil.run.node_process") + 1].decode()
    return None


def wait_running(p: subprocess.Popen, log: Path, min_bytes: int = 20_000,
                 timeout: float = 60.0) -> dict[str, int]:
    """Wait until the run's log has grown; returns ``{role: pid}`` of its node children."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if p.poll() is not None:
            raise AssertionError(f"hil ended early: {p.communicate()}")
        if log.exists() and log.stat().st_size > min_bytes:
            kids = {role_of(k): k for k in children_of(p.pid)}
            kids.pop(None, None)
            if len(kids) == 2:
                return kids  # type: ignore[return-value]
        time.sleep(0.05)
    raise AssertionError("the run did not get going")


def gone(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return True
    return "zombie" in status


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:")]


def assert_clean_exit(r_stderr: str, kids: list[int], can_dir: Path) -> None:
    """No traceback, no process and no socket left behind."""
    assert "Traceback" not in r_stderr, r_stderr
    for k in kids:
        assert gone(k), f"child {k} still running"
    assert not list(can_dir.glob("**/*.sock")), "stale unixcan sockets"


def assert_log_parseable(log: Path, min_lines: int = 1) -> list[str]:
    lines = log.read_text().splitlines()
    assert len(lines) >= min_lines
    bad = [ln for ln in lines if not CANDUMP_LINE.fullmatch(ln)]
    assert bad == [], bad[:3]
    return lines
