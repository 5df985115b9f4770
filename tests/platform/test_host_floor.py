"""The host floor (``hil.bench.hostfloor``): a bare 1 ms loop per node CPU, its stalls and lost
periods, and the stalls both CPUs see at once. Mechanics only: the stalls are made by stopping
the probes (SIGSTOP), which a loaded host can only lengthen."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest
from clihelp import children_of, env, gone, start_hil

from hil.bench.hostfloor import PERIOD_NS, ROLES, coincident, host_floor, probe

STOP_S = 0.06  # each probe is stopped this long: at least 59 periods lost, one stall


def test_coincident_counts_the_intervals_that_overlap_one_of_the_other() -> None:
    a = [(0, 10), (20, 30), (40, 50), (60, 70)]
    b = [(5, 6), (30, 35), (51, 59), (65, 100)]
    # (0,10)~(5,6); (20,30)~(30,35) touch at 30; (40,50) none; (60,70)~(65,100)
    assert coincident(a, b) == 3
    assert coincident(a, []) == 0 and coincident([], b) == 0
    assert coincident(b, a) == 3  # (51,59) meets nothing


def test_an_unstopped_probe_accounts_for_every_period() -> None:
    t0 = time.monotonic_ns() + PERIOD_NS
    r = probe(0.2, t0, 250_000)
    # every period was either woken for or counted lost (the last skip may overshoot)
    assert r["late_n"] + r["periods_lost"] >= 200
    assert r["late_n"] <= 200 and r["stalls"] == len(r["stall_intervals_ns"])


def test_a_stall_on_both_cpus_is_counted_per_role_and_as_coincident() -> None:
    def stall_both(pids: list[int], t0_ns: int) -> None:
        def stop() -> None:
            time.sleep(max(0.0, (t0_ns - time.monotonic_ns()) / 1e9) + 0.3)
            for pid in pids:
                os.kill(pid, signal.SIGSTOP)
            time.sleep(STOP_S)
            for pid in pids:
                os.kill(pid, signal.SIGCONT)
        threading.Thread(target=stop, daemon=True).start()

    r = host_floor(1.0, started=stall_both)
    for role in ROLES:
        assert r[role]["periods_lost"] >= round(STOP_S * 1000) - 1
        assert r[role]["stalls"] >= 1
        assert r[role]["rt_means"]["sched"]  # what was in effect is reported
    assert r["coincident_stalls"] >= 1
    assert r["stall_us"] == 500 and r["seconds"] == 1.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stopped_bench_leaves_no_probe_running(tmp_path: Path, sig: signal.Signals) -> None:
    """``hil bench --only host-floor`` stopped by Ctrl-C or SIGTERM while its probes spin:
    exit 130, no traceback, both probes gone."""
    p = start_hil("bench", "--only", "host-floor", "--realtime-duration", "60", "--out",
                  str(tmp_path / "b"), env=env(tmp_path))
    t_end = time.monotonic() + 60
    while len(kids := children_of(p.pid)) < len(ROLES) and time.monotonic() < t_end:
        assert p.poll() is None, p.communicate()
        time.sleep(0.05)
    time.sleep(3.0)  # past the probes' common start
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130 and "Traceback" not in err, err
    t_end = time.monotonic() + 10
    while not all(gone(k) for k in kids) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert all(gone(k) for k in kids)
