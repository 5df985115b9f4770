"""Realtime mode's mechanics, on any host, loaded or not: never a timing threshold.

* The real-time means (``hil.run.rt``) are in effect in the live children as ``metrics.json``
  records them (policy and priority, CPU, locked memory, read from ``/proc`` and
  ``os.sched_get*`` while the run goes on), or named as unavailable in one ``note:`` line; on a
  host that permits them (probed) they are all in effect; ``--rt off`` runs without any; a
  process that may not have them (a non-root user) runs without them and says so.
* Neither node waits for the other: with the ECU stopped (SIGSTOP) the plant ticks on, holds
  the last command for its communication watchdog's timeout, then switches the bridge off.
* Misses are counted: a node stopped for S ms has at least S - 1 missed periods in one run.
* The stop paths work under SCHED_FIFO: SIGTERM stops a run cleanly; the ECU's task watchdog
  (one priority above the task) still catches a task that never returns.
* The loop creates no reference cycle, so the collector can stay off in it.

Bounds are only ever lower bounds that a loaded host can only raise (a stop of S ms is at least
S ms long), or facts of plant time (ticks), never wall-clock speed.
"""

from __future__ import annotations

import errno
import gc
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from clihelp import (
    REPO,
    assert_clean_exit,
    env,
    error_lines,
    gone,
    hil,
    start_hil,
    wait_running,
)

from canlayer.framelog import FrameLog
from canlayer.transport import open_bus
from firmware.node import make_ecu
from hil.run import drivers, rt
from hil.run.drivers import (
    GC_YOUNG_LIMIT,
    PERIOD_NS,
    SEND_BACKLOG_FRAMES,
    SEND_TIMEOUT_S,
    LoopStats,
    NodeFailure,
    RealtimePolicy,
    TxBacklog,
    must_yield,
    periods_lost,
    run_ecu_realtime,
    run_plant,
)
from hil.run.timing_plot import display_edges_us, plot_timing, rebin
from hil.targets import get_target
from plant_emulator.node import PLANT_RX_TIMEOUT_PERIODS, PlantNode

pytestmark = pytest.mark.slow

ECU_STOP_S = 0.2  # SIGSTOP of the ECU child: at least 199 periods lost
PLANT_STOP_S = 0.03  # SIGSTOP of the plant child: at least 29 periods late
PERIOD_S = PERIOD_NS / 1e9
ETB = get_target("etb")


# ---------------------------------------------------------------------------- helpers
def _probe(code: str) -> bool:
    """Whether a fresh process of this host may do ``code`` (the means' permission)."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def host_permits_fifo() -> bool:
    return _probe(f"import os; os.sched_setscheduler(0, os.SCHED_FIFO, "
                  f"os.sched_param({rt.FIFO_PRIORITY}))")


def host_permits_mlockall() -> bool:
    return _probe("import ctypes, sys; sys.exit(ctypes.CDLL(None).mlockall(3))")


def live_means(pid: int) -> dict:
    """What a live process has: the main thread's policy, priority and CPUs, every thread's
    (policy, priority), and its locked memory (kB)."""
    threads = []
    for task in sorted(Path(f"/proc/{pid}/task").iterdir()):
        tid = int(task.name)
        threads.append((os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
    status = Path(f"/proc/{pid}/status").read_text()
    vmlck = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("VmLck:")))
    return {"policy": os.sched_getscheduler(pid),
            "priority": os.sched_getparam(pid).sched_priority,
            "cpus": os.sched_getaffinity(pid), "threads": threads, "vmlck_kb": vmlck}


def stop_for(pid: int, seconds: float) -> None:
    """SIGSTOP ``pid`` for at least ``seconds``."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def rt_notes(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines()
            if ln.startswith("note:") and "real-time means" in ln]


def check_live_against_record(live: dict, record: dict, runner_cpus: set[int]) -> None:
    """The live process has exactly the means its record says are in effect."""
    fifo = record["sched"].startswith("SCHED_FIFO")
    assert (live["policy"] == os.SCHED_FIFO) == fifo, (live, record)
    if fifo:
        assert record["sched"] == f"SCHED_FIFO {live['priority']}"
        assert live["priority"] == rt.FIFO_PRIORITY
        # the other Python threads (the ECU's task watchdog) one above: they preempt the task
        others = [t for t in live["threads"] if t[0] == os.SCHED_FIFO and t[1] != rt.FIFO_PRIORITY]
        assert all(t[1] == rt.FIFO_PRIORITY + 1 for t in others), live
    assert live["cpus"] == ({record["cpu"]} if record["cpu"] is not None else runner_cpus)
    assert (live["vmlck_kb"] > 0) == record["mlockall"], (live, record)
    assert record["gc"] in ("frozen", "on")


def longest_run(mask: np.ndarray) -> tuple[int, int]:
    """(start, length) of the longest run of True in ``mask``."""
    best = (0, 0)
    start = None
    for i, v in enumerate(np.append(mask, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best[1]:
                best = (start, i - start)
            start = None
    return best


# ---------------------------------------------------------------------------- pure parts
def test_the_priorities_sit_below_the_kernels_interrupt_threads() -> None:
    """Threaded IRQ handlers run at SCHED_FIFO 50 (the kernel's default): the loop below them
    (never holding up an interrupt thread with its spin), the watchdog one above the loop."""
    assert rt.FIFO_PRIORITY == 49 and rt.HELPER_PRIORITY == rt.FIFO_PRIORITY + 1 == 50


def test_the_ecu_and_the_plant_get_a_cpu_each() -> None:
    assert rt.cpu_for("ecu", {0, 1}) == 1 and rt.cpu_for("plant", {0, 1}) == 0
    assert rt.cpu_for("ecu", {0, 2, 5, 7}) == 7 and rt.cpu_for("plant", {0, 2, 5, 7}) == 5
    assert rt.cpu_for("ecu", {3}) is None and rt.cpu_for("plant", {3}) is None


def test_means_the_host_refuses_are_named_with_their_reason(monkeypatch) -> None:
    def refuse(*args):  # type: ignore[no-untyped-def]
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    pinned: list[int] = []
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", lambda tid, cpus: pinned.append(tid))
    monkeypatch.setattr(rt, "lock_memory", lambda: "Cannot allocate memory (RLIMIT_MEMLOCK)")
    monkeypatch.setattr(rt, "freeze_gc", lambda: None)  # not this test process's collector
    means = rt.apply("ecu", {0, 1})
    assert (means.sched, means.cpu, means.mlockall, means.gc) == ("SCHED_OTHER", None, False,
                                                                  "frozen")
    assert pinned == []  # a SCHED_OTHER process is never pinned: it could not leave a busy CPU
    assert set(means.unavailable) == {"sched", "cpu", "mlockall"}
    assert "Operation not permitted" in means.unavailable["sched"]
    assert means.unavailable["sched"].startswith(f"SCHED_FIFO {rt.FIFO_PRIORITY}")
    assert means.unavailable["cpu"] == rt.UNPINNED_WITHOUT_FIFO
    note = rt.fallback_note({"ecu": means.as_dict(), "plant": means.as_dict()})
    assert note is not None and "\n" not in note
    assert note.count("Operation not permitted") == 1  # once for both roles
    assert "RLIMIT_MEMLOCK" in note and "--rt off" in note
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: None)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    refused_pin = rt.apply("ecu", {0, 1})
    assert refused_pin.fifo and refused_pin.cpu is None
    assert "Operation not permitted" in refused_pin.unavailable["cpu"]
    one_cpu = rt.apply("plant", {0})
    assert one_cpu.fifo and one_cpu.cpu is None and "1 CPU(s)" in one_cpu.unavailable["cpu"]
    only_plant = rt.fallback_note({"ecu": rt.RtMeans().as_dict(), "plant": means.as_dict()})
    assert only_plant is not None and "plant sched:" in only_plant
    assert rt.fallback_note({"ecu": rt.RtMeans().as_dict(), "plant": None}) is None


def test_apply_gives_the_loop_and_its_helper_threads_their_means(monkeypatch) -> None:
    calls: list[tuple] = []
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda tid, pol, p: calls.append(("sched", tid, p.sched_priority)))
    monkeypatch.setattr(os, "sched_setaffinity", lambda tid, cpus: calls.append(("cpu", tid,
                                                                               cpus)))
    monkeypatch.setattr(rt, "lock_memory", lambda: None)
    monkeypatch.setattr(rt, "freeze_gc", lambda: None)
    release = threading.Event()
    helper = threading.Thread(target=release.wait, daemon=True)
    helper.start()
    try:
        means = rt.apply("plant", {0, 1})
    finally:
        release.set()
        helper.join()
    assert means.as_dict() == {"sched": f"SCHED_FIFO {rt.FIFO_PRIORITY}", "cpu": 0,
                               "mlockall": True, "gc": "frozen", "unavailable": {}}
    assert ("sched", 0, rt.FIFO_PRIORITY) in calls and ("cpu", 0, {0}) in calls
    assert ("sched", helper.native_id, rt.FIFO_PRIORITY + 1) in calls
    assert ("cpu", helper.native_id, {0}) in calls


def test_skipped_periods_are_misses_in_one_run() -> None:
    st = LoopStats()
    st.late(False)
    st.skipped(30)  # the host took 30 whole periods from the ECU
    st.late(True)  # and the tick after them ended late too
    st.late(False)
    st.late(True)
    assert (st.deadline_misses, st.missed_periods, st.max_miss_run) == (32, 30, 31)
    assert periods_lost(PERIOD_NS - 1, 100) == 0
    assert periods_lost(30 * PERIOD_NS + 5, 100) == 30
    assert periods_lost(30 * PERIOD_NS, 7) == 7  # never past the run's end


class _Peer:
    """A bus whose one peer takes frames only while ``reading``."""

    def __init__(self) -> None:
        self.reading = True
        self.got: list[int] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        assert timeout == 0.0  # a realtime send never waits
        if not self.reading:
            raise can.CanOperationError("unixcan: send timed out: member x is not reading")
        self.got.append(msg.arbitration_id)


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=i, data=b"", is_extended_id=False)


def test_realtime_sends_never_wait_and_lose_nothing_a_short_stall_would_not(
        monkeypatch) -> None:
    peer, st = _Peer(), LoopStats()
    backlog = TxBacklog(peer, st)  # type: ignore[arg-type]
    backlog.send(_frame(1))
    peer.reading = False  # the peer stalls: frames wait, in order
    for i in range(2, 12):
        backlog.send(_frame(i))
    assert peer.got == [1] and len(backlog.frames) == 10
    peer.reading = True  # back: the next send (or the loop's sleep) hands all over, in order
    backlog.flush()
    assert peer.got == list(range(1, 12)) and st.tx_dropped == 0 and st.tx_backlog_max == 10
    peer.reading = False  # a long stall: the oldest frames are the ones lost
    for i in range(SEND_BACKLOG_FRAMES + 5):
        backlog.send(_frame(0x100 + i))
    assert st.tx_dropped == 5 and backlog.frames[0].arbitration_id == 0x105
    clock = [time.monotonic_ns()]
    monkeypatch.setattr(drivers.time, "monotonic_ns", lambda: clock[0])
    clock[0] += int(SEND_TIMEOUT_S * 1e9) + 1  # nothing taken for SEND_TIMEOUT_S: not reading
    with pytest.raises(NodeFailure, match="not reading"):
        backlog.send(_frame(0x7FF))


def test_a_busy_fifo_loop_gives_its_core_away() -> None:
    limit = 100_000_000
    assert not must_yield(limit - 1, 0, limit) and must_yield(limit, 0, limit)
    assert not must_yield(10**12, 0, None)  # SCHED_OTHER: the kernel shares the core


def test_the_histograms_are_exported_compactly_and_drawn(tmp_path: Path) -> None:
    st = LoopStats()
    for ns in (1_000_000, 1_400_000, 999_000, 1_000_000, 3_500_000):  # jitter 0 .. 2.5 ms
        st.period(ns)
    for ns in (300, 300, 1_200, 2_600_000):
        st.wakeup.add(ns)
    h = st.histograms()  # bins (edge[i-1], edge[i]]: 1 us wide below 2 ms, 10 us above
    assert h["period_jitter"] == {"edges_us": [1, 400, 2500], "counts": [3, 1, 1]}
    assert h["wakeup"] == {"edges_us": [1, 2, 2600], "counts": [2, 1, 1]}
    display = display_edges_us(3000)
    assert display[0] == 0.5 and display[-1] >= 3000 and np.all(np.diff(display) >= 0.5)
    assert rebin(h["wakeup"]["edges_us"], h["wakeup"]["counts"], display).sum() == 4
    report = {"loop": st.summary(), "histograms": h,
              "rt_means": {"sched": "SCHED_FIFO 49", "cpu": 1, "mlockall": True}}
    out = tmp_path / "timing.png"
    plot_timing({"ecu": report, "plant": report}, out, "test")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    with pytest.raises(ValueError, match="not a realtime run"):
        plot_timing({"ecu": {"histograms": {}}, "plant": {}}, out, "lockstep")


def test_a_realtime_tick_creates_no_reference_cycle(tmp_path: Path) -> None:
    """Both realtime drivers, their nodes, the frame log and two unixcan buses, 1500 ticks with
    the collector off from the loops' start: no object of theirs is left for the collector
    (reference counting frees every frame and message of a tick), and the count of live young
    objects stays far below the drivers' guard. This is why the collector can stay off."""
    spec = ETB.bus_spec()
    n = 1500
    setpoints = ETB.make_profile("sine", n * PERIOD_S, 0)
    ecu = make_ecu(ETB.ecu, spec)
    plant = PlantNode(ETB.plant, spec, ETB.plant.make_bench(spec, setpoints, 0), setpoints, [],
                      False, trace_dir=tmp_path / "parts")
    log = FrameLog(tmp_path / "frames.log", "gc", False, frozenset(spec.by_id))
    ecu_bus, plant_bus = open_bus("unixcan", "gc"), open_bus("unixcan", "gc")
    barrier, t0, stop, ecu_stats = threading.Barrier(2), {}, threading.Event(), []

    def start() -> int:
        if barrier.wait() == 0:
            gc.collect()
            gc.freeze()  # everything built so far is out of the count
            gc.disable()
            t0["ns"] = time.monotonic_ns() + 20_000_000
        barrier.wait()
        return t0["ns"]

    # the drivers must not touch the collector here: this test holds it off for both threads;
    # no spin: two threads of one process spinning would pass the GIL only every 5 ms
    keep = RealtimePolicy(spin_ns=0, collector_off=False)
    th = threading.Thread(target=lambda: ecu_stats.append(
        run_ecu_realtime(ecu, ecu_bus, stop, start, n, None, keep)))
    was_enabled = gc.isenabled()
    try:
        th.start()
        st = run_plant(plant, plant_bus, log, False, stop, start, rt=keep)
        th.join()
        young = gc.get_count()[0]
        unreachable = gc.collect()
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
        log.close()
        plant.trace.close(tmp_path / "trace.npz")
        ecu_bus.shutdown()
        plant_bus.shutdown()
    assert st.error is None and ecu_stats[0].error is None
    assert st.ticks == n and ecu_stats[0].ticks + ecu_stats[0].missed_periods == n
    assert unreachable == 0
    assert young < GC_YOUNG_LIMIT // 10


# ---------------------------------------------------------------------------- whole runs
def test_means_applied_plant_holds_the_command_and_stops_are_counted(tmp_path: Path) -> None:
    """A 6 s realtime run: the live children have the means their record says (all of them,
    on a host that permits them); the ECU stopped for 200 ms: the plant ticks on (it neither
    waits for the actuation nor blocks on the ECU's full queue), holds the last command for
    its watchdog's timeout, then switches the bridge off; the plant stopped for 30 ms; each
    stop is counted as missed periods, in one run. timing.png is drawn."""
    out = tmp_path / "o"
    p = start_hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--duration", "6",
                  "--profile", "sine", "--out", str(out), env=env(tmp_path))
    try:
        kids = wait_running(p, out / "frames.log")
        live = {role: live_means(pid) for role, pid in kids.items()}
        time.sleep(1.0)
        stop_for(kids["ecu"], ECU_STOP_S)
        time.sleep(1.0)
        stop_for(kids["plant"], PLANT_STOP_S)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    m = json.loads((out / "metrics.json").read_text())
    runner_cpus = os.sched_getaffinity(0)
    for role in ("ecu", "plant"):
        check_live_against_record(live[role], m["rt_means"][role], runner_cpus)
    unavailable = {k for r in m["rt_means"].values() for k in r["unavailable"]}
    assert len(rt_notes(err)) == (1 if unavailable else 0), err
    if host_permits_fifo():
        assert all(r["sched"] == f"SCHED_FIFO {rt.FIFO_PRIORITY}" for r in m["rt_means"].values())
    if host_permits_mlockall():
        assert all(r["mlockall"] for r in m["rt_means"].values())
    if len(runner_cpus) >= 2:
        assert m["rt_means"]["ecu"]["cpu"] != m["rt_means"]["plant"]["cpu"]
        assert None not in (m["rt_means"]["ecu"]["cpu"], m["rt_means"]["plant"]["cpu"])
    assert all(r["gc"] == "frozen" for r in m["rt_means"].values())

    # the ECU's stop: periods lost, in one run of misses, and counted as deadline misses
    lost = int(ECU_STOP_S / PERIOD_S) - 1
    assert m["missed_periods_ecu"] >= lost and m["max_miss_run_ecu"] >= lost
    assert m["deadline_misses_ecu"] >= m["missed_periods_ecu"]
    # the plant's stop: at least that many of its ticks late, in one run
    late = int(PLANT_STOP_S / PERIOD_S) - 1
    assert m["deadline_misses_plant"] >= late and m["max_miss_run_plant"] >= late
    assert m["missed_periods_plant"] == 0  # the plant makes every period up
    # the plant did not wait for the stopped ECU: frames to its full queue were dropped, and
    # (on a SCHED_FIFO plant, which the host does not hold up) its misses never ran as long as
    # the stop: a plant blocked on the ECU would have missed ~ the whole stop in one run
    assert m["tx_dropped_plant"] >= 1 and m["tx_backlog_max_plant"] == SEND_BACKLOG_FRAMES
    if m["rt_means"]["plant"]["sched"].startswith("SCHED_FIFO"):
        assert m["max_miss_run_plant"] < lost // 2

    with np.load(out / "trace.npz") as tr:
        fresh, hb, duty = tr["act_fresh"], tr["hbridge"], tr["duty"]
        assert len(fresh) == 6000
        start, length = longest_run(fresh == 0.0)
        assert length >= lost // 2  # plant ticks without a command: it ran on, in plant time
        last = start - 1  # the last tick with a fresh command before the stop
        off = last + PLANT_RX_TIMEOUT_PERIODS  # the plant's comm watchdog times out here
        assert np.all(duty[last:off] == duty[last]) and np.all(hb[last:off] == hb[last])
        assert np.all(hb[off:start + length] == 0.0) and np.all(duty[off:start + length] == 0.0)
        assert fresh[start + length] == 1.0  # and commands again once the ECU is back
    assert (out / "timing.png").read_bytes()[:4] == b"\x89PNG"


def test_rt_off_runs_without_any_means(tmp_path: Path) -> None:
    out = tmp_path / "o"
    p = start_hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--duration", "3",
                  "--rt", "off", "--no-plot", "--out", str(out), env=env(tmp_path))
    try:
        kids = wait_running(p, out / "frames.log")
        live = {role: live_means(pid) for role, pid in kids.items()}
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["rt"] == "off" and rt_notes(err) == []
    off = {**rt.RtMeans().as_dict(), "spin_us": 300}
    assert m["rt_means"] == {"ecu": off, "plant": off}
    for role in ("ecu", "plant"):
        assert live[role]["policy"] == os.SCHED_OTHER
        assert all(t[0] == os.SCHED_OTHER for t in live[role]["threads"])
        assert live[role]["cpus"] == os.sched_getaffinity(0) and live[role]["vmlck_kb"] == 0
    assert not (out / "timing.png").exists()  # --no-plot


def test_sigterm_stops_a_sched_fifo_run_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "o"
    p = start_hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--duration", "60",
                  "--no-plot", "--out", str(out), env=env(tmp_path))
    try:
        kids = wait_running(p, out / "frames.log")
        policies = {role: os.sched_getscheduler(pid) for role, pid in kids.items()}
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)  # a hang guard, not a speed bound
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    if host_permits_fifo():
        assert set(policies.values()) == {os.SCHED_FIFO}
    assert p.returncode == 130, err
    assert error_lines(err) == [f"error: interrupted; partial results in {out}/"], err
    assert_clean_exit(err, list(kids.values()), tmp_path / "can")
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and m["simulated_s"] < 60
    for role in ("ecu", "plant"):
        report = json.loads((out / f"{role}_report.json").read_text())
        assert report["interrupted"] is True and report["rt_means"] == m["rt_means"][role]


def test_a_killed_runner_takes_its_sched_fifo_children_with_it(tmp_path: Path) -> None:
    """SIGKILL to the runner (no handler runs, its pipes close): each SCHED_FIFO child gets its
    parent-death SIGTERM and stops; none is left spinning on a core."""
    out = tmp_path / "o"
    p = start_hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--duration", "60",
                  "--no-plot", "--out", str(out), env=env(tmp_path))
    try:
        kids = wait_running(p, out / "frames.log")
    finally:
        p.kill()
        p.communicate()
    t_end = time.monotonic() + 30.0  # a hang guard, not a speed bound
    while time.monotonic() < t_end and not all(gone(k) for k in kids.values()):
        time.sleep(0.1)
    assert all(gone(k) for k in kids.values()), kids
    for role in ("ecu", "plant"):
        assert json.loads((out / f"{role}_report.json").read_text())["interrupted"] is True


def test_the_task_watchdog_catches_a_hung_task_under_sched_fifo(tmp_path: Path) -> None:
    """ecu-hang@1.0 in realtime: the task spins from tick 1000 at the loop's priority, and the
    watchdog thread (one above, on the same CPU) still ends the ECU with its verdict."""
    out = tmp_path / "o"
    r = hil("run", "etb", "--mode", "realtime", "--transport", "unix", "--duration", "5",
            "--fault", "ecu-hang@1.0", "--no-plot", "--out", str(out), env=env(tmp_path),
            timeout=120)
    assert r.returncode == 1, r.stderr
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and "ECU watchdog" in lines[0] and "tick 1000" in lines[0], r.stderr
    assert_clean_exit(r.stderr, [], tmp_path / "can")
    m = json.loads((out / "metrics.json").read_text())
    assert m["watchdog_tick"] == 1000
    if host_permits_fifo():
        assert m["rt_means"]["ecu"]["sched"] == f"SCHED_FIFO {rt.FIFO_PRIORITY}"


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and setpriv to drop capabilities")
def test_without_cap_sys_nice_and_cap_ipc_lock_the_run_goes_on_and_says_so(
        tmp_path: Path) -> None:
    """Without CAP_SYS_NICE and CAP_IPC_LOCK (a container's default; RLIMIT_RTPRIO 0 and a
    user's RLIMIT_MEMLOCK), SCHED_FIFO and mlockall are refused: one note names them, the run
    goes on without them, unpinned; the frozen collector needs no privilege and stays."""
    out = tmp_path / "o"
    r = subprocess.run(
        ["setpriv", "--bounding-set", "-sys_nice,-ipc_lock", "--", sys.executable, "-m",
         "hil.cli", "run", "etb", "--mode", "realtime", "--transport", "unix", "--duration",
         "1", "--no-plot", "--out", str(out)],
        capture_output=True, text=True, timeout=120, cwd=REPO,
        env=env(tmp_path))
    assert "Traceback" not in r.stderr, r.stderr
    if _probe_capless("import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(49))"):
        pytest.skip("RLIMIT_RTPRIO permits SCHED_FIFO without the capability here")
    assert r.returncode == 0, r.stderr
    notes = rt_notes(r.stderr)
    assert len(notes) == 1 and "SCHED_FIFO" in notes[0] and "mlockall" in notes[0], r.stderr
    assert "ecu" not in notes[0] and "plant" not in notes[0]  # one reason for both, once
    m = json.loads((out / "metrics.json").read_text())
    for record in m["rt_means"].values():
        assert record["sched"] == "SCHED_OTHER" and record["mlockall"] is False
        assert record["cpu"] is None and set(record["unavailable"]) == {"sched", "mlockall",
                                                                        "cpu"}
        assert record["gc"] == "frozen" and record["spin_us"] == 300


def _probe_capless(code: str) -> bool:
    return subprocess.run(["setpriv", "--bounding-set", "-sys_nice,-ipc_lock", "--",
                           sys.executable, "-c", code], capture_output=True).returncode == 0
