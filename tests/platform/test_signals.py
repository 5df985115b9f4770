"""SIGINT and SIGTERM at 20 random moments of a run, start-up included, to the runner alone (a
``kill``) or to its whole process group (a terminal's Ctrl-C, a ``timeout`` or a service
manager): every time exit status 130 with one ``error: interrupted`` line, no traceback from
any process, no process and no socket left, and a parseable ``frames.log`` where one was
written. A signal to one child alone fails the run (exit status 1), never passes as a clean
run.

The moments are drawn (seeded) from the instant ``hil`` has its handlers (its SIGTERM bit in
``/proc/PID/status`` SigCgt) to a few seconds into the run; the first ~1.5 s are start-up (the
children import, build their nodes, open their buses and wait for GO).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from clihelp import REPO, assert_log_parseable, env, error_lines, node_processes, wait_running

N_MOMENTS = 20
LATEST_S = 4.0
KINDS = (("runner", signal.SIGINT), ("runner", signal.SIGTERM),
         ("group", signal.SIGINT), ("group", signal.SIGTERM))


def _moments() -> list[tuple[float, str, signal.Signals]]:
    rng = random.Random(20261214)
    # half of them in the first 1.5 s (start-up), the rest up to LATEST_S
    delays = [rng.uniform(0.0, 1.5) for _ in range(N_MOMENTS // 2)]
    delays += [rng.uniform(1.5, LATEST_S) for _ in range(N_MOMENTS - len(delays))]
    return [(d, *KINDS[i % len(KINDS)]) for i, d in enumerate(delays)]


def _catches(pid: int, sig: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    line = next(ln for ln in status.splitlines() if ln.startswith("SigCgt:"))
    return bool(int(line.split()[1], 16) >> (sig - 1) & 1)


def _start(tmp: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", "etb", "--profile", "sine", "--duration", "60",
         "--transport", "unix", "--out", str(tmp / "o")],
        cwd=REPO, env=env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)  # its own group: a group signal reaches nothing else


def _one(tmp: Path, delay: float, to: str, sig: signal.Signals) -> tuple[int, str, Path]:
    p = _start(tmp)
    t_end = time.monotonic() + 30
    while not _catches(p.pid, signal.SIGTERM) and time.monotonic() < t_end:
        time.sleep(0.001)
    time.sleep(delay)
    if to == "group":
        os.killpg(p.pid, sig)
    else:
        p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    return p.returncode, err, tmp


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):  # type: ignore[no-untyped-def]
    root = tmp_path_factory.mktemp("sig")
    cases = _moments()
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(_one, root / f"m{i:02d}", d, to, sig)
                   for i, (d, to, sig) in enumerate(cases)]
        return [(case, f.result()) for case, f in zip(cases, futures, strict=True)]


def test_the_moments_cover_start_up_and_the_run():
    delays = [d for d, _, _ in _moments()]
    assert len(delays) == N_MOMENTS and min(delays) < 0.2 and max(delays) > 2.0


@pytest.mark.parametrize("i", range(N_MOMENTS))
def test_a_signal_at_any_moment_is_an_interrupted_run(outcomes, i: int) -> None:
    (delay, to, sig), (rc, err, tmp) = outcomes[i]
    what = f"{sig.name} to the {to} {delay:.3f} s after start"
    assert "Traceback" not in err, (what, err)
    assert rc == 130, (what, rc, err)
    errors = error_lines(err)
    assert len(errors) == 1 and errors[0].startswith("error: interrupted"), (what, err)
    assert node_processes(str(tmp)) == [], what
    assert not list((tmp / "can").glob("**/*.sock")), what
    log = tmp / "o" / "frames.log"
    if log.exists() and log.stat().st_size:
        assert_log_parseable(log)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
@pytest.mark.parametrize("role", ["ecu", "plant"])
def test_a_signal_to_one_child_fails_the_run(tmp_path: Path, role: str, sig: int) -> None:
    p = _start(tmp_path)
    kids = wait_running(p, tmp_path / "o" / "frames.log")
    os.kill(kids[role], sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 1, err
    assert "Traceback" not in err
    assert len(error_lines(err)) >= 1 and node_processes(str(tmp_path)) == []
    assert_log_parseable(tmp_path / "o" / "frames.log")
