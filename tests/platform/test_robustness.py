"""The bench never hangs and never mixes runs: stopped or hung nodes, a member that never reads,
two runs at once, a foreign member at start, python-can configured for a physical bus.

Each failing run must end within a stated bound with one clear error line, exit status 1, its
partial frames.log flushed and parseable, no process and no socket left. The bounds: a silent
ECU is found by the plant in ``LOCKSTEP_GUARD_S`` (1 s), a stopped plant by the runner in
``STALL_S`` (3 s), a member that stops reading by a send timeout (0.5 s); stopping the children
takes at most ``CHILD_STOP_TIMEOUT_S`` (3 s) more.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import can
import numpy as np
import pytest
from clihelp import (
    assert_clean_exit,
    assert_log_parseable,
    env,
    error_lines,
    hil,
    start_hil,
    wait_running,
)
from hilrun import payloads, run_scenario

from canlayer.transport.unixcan import UnixCanBus
from hil.run.drivers import LOCKSTEP_GUARD_S, SEND_TIMEOUT_S
from hil.run.runner import STALL_S

BOUND_S = 6.0  # from the fault to the runner's exit, on a loaded 2-core machine


def long_run(tmp_path: Path, *extra: str):  # type: ignore[no-untyped-def]
    out = tmp_path / "o"
    p = start_hil("run", "etb", "--profile", "sine", "--duration", "120", "--transport", "unix",
                  "--out", str(out), *extra, env=env(tmp_path))
    return p, out


def finish(p, t_fault: float) -> tuple[str, float]:  # type: ignore[no-untyped-def]
    _, err = p.communicate(timeout=60)
    return err, time.monotonic() - t_fault


@pytest.mark.parametrize("role", ["ecu", "plant"])
def test_a_stopped_node_ends_the_run_with_an_error(tmp_path: Path, role: str) -> None:
    p, out = long_run(tmp_path)
    kids = wait_running(p, out / "frames.log")
    os.kill(kids[role], signal.SIGSTOP)
    t_fault = time.monotonic()
    err, took = finish(p, t_fault)
    assert p.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1, err
    if role == "ecu":  # found by the lockstep guard, or first by the send timeout (its queue)
        assert ("no accepted ETB_ACTUATION from the ECU" in lines[0]
                or f"{kids['ecu']}-0.sock" in lines[0] and "is not reading" in lines[0]), lines
        assert took < LOCKSTEP_GUARD_S + BOUND_S
    else:
        # found by the ECU (no sync for the guard time) or by the runner (no heartbeat)
        assert ("the plant made no progress" in lines[0]
                or "BENCH_SYNC for" in lines[0] and "the plant is stopped" in lines[0]), lines
        assert took < min(STALL_S, LOCKSTEP_GUARD_S) + BOUND_S
    assert "partial results in" in lines[0]
    assert_clean_exit(err, list(kids.values()), tmp_path / "can")
    assert_log_parseable(out / "frames.log", 400)  # flushed, no torn line
    m = json.loads((out / "metrics.json").read_text())
    assert m["error"] and m["error"] in lines[0]


def test_a_member_that_never_reads_ends_the_run_with_an_error(tmp_path: Path) -> None:
    p, out = long_run(tmp_path)
    kids = wait_running(p, out / "frames.log")
    channel = json.loads((out / "run_config.json").read_text())["channel"]
    os.environ["HIL_CAN_DIR"] = str(tmp_path / "can")  # the fixture's, for this process too
    deaf = UnixCanBus(channel=channel)  # joins, never calls recv
    try:
        t_fault = time.monotonic()
        err, took = finish(p, t_fault)
    finally:
        deaf.shutdown()
    assert p.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1 and "not reading" in lines[0], err
    assert took < SEND_TIMEOUT_S + BOUND_S
    assert_clean_exit(err, list(kids.values()), tmp_path / "can")
    assert_log_parseable(out / "frames.log", 400)


def test_a_firmware_task_that_never_returns_is_caught_by_the_watchdog(tmp_path: Path) -> None:
    """Fault ecu-hang@1.0: the task loops from tick 1000. The task watchdog (a thread the task
    cannot block) reports it and ends the ECU; the plant's communication watchdog switches the
    bridge off within 10 ms of the last command the ECU sent (tick 999)."""
    out = tmp_path / "o"
    t0 = time.monotonic()
    r = hil("run", "etb", "--profile", "sine", "--duration", "20", "--transport", "unix",
            "--fault", "ecu-hang@1.0", "--out", str(out), env=env(tmp_path))
    assert r.returncode == 1, r.stderr
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and "ECU watchdog" in lines[0] and "tick 1000" in lines[0], r.stderr
    assert time.monotonic() - t0 < 60  # not the 20 s of the scenario: it stopped early
    assert_clean_exit(r.stderr, [], tmp_path / "can")
    with np.load(out / "trace.npz") as tr:
        hb, duty = tr["hbridge"], tr["duty"]
        assert hb[990] == 1.0  # running before the hang
        off = int(np.nonzero(hb[1000:] == 0.0)[0][0]) + 1000
        assert off <= 999 + 10  # outputs safe within 10 ms of the last kick
        assert np.all(hb[off:] == 0.0) and np.all(duty[off:] == 0.0)
    m = json.loads((out / "metrics.json").read_text())
    assert m["watchdog_tick"] == 1000 and m["lockstep_lost_at_ms"] == 1000


def test_a_hung_task_in_the_thread_mode_is_reported_too(tmp_path: Path) -> None:
    from hil.errors import RunFailed

    with pytest.raises(RunFailed, match="ECU watchdog|lockstep lost"):
        run_scenario(tmp_path / "h", profile="step", duration_s=2.0, faults=["ecu-hang@0.5"])


def test_a_silent_ecu_in_the_one_thread_virtual_run_ends_with_an_error(tmp_path: Path,
                                                                       monkeypatch) -> None:
    """A virtual lockstep run has both nodes in one thread: an ECU that goes silent without a
    planned fault (its task returns, but it sends nothing from tick 300) must still be found
    by the plant's lockstep guard, the run ending with an error and not hanging."""
    import hil.run.nodes
    from hil.errors import RunFailed

    real = hil.run.nodes.make_ecu

    def make_silent(*args, **kwargs):  # type: ignore[no-untyped-def]
        node = real(*args, **kwargs)
        tick = node.tick

        def silent_from_300():  # type: ignore[no-untyped-def]
            out = tick()
            return out if node.tick_count <= 300 else []

        node.tick = silent_from_300
        return node

    monkeypatch.setattr(hil.run.nodes, "make_ecu", make_silent)
    t0 = time.monotonic()
    with pytest.raises(RunFailed, match="no accepted ETB_ACTUATION from the ECU.*lockstep lost"):
        run_scenario(tmp_path / "s", profile="step", duration_s=5.0)
    assert time.monotonic() - t0 < 60  # a backstop, not a timing bound
    m = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert m["lockstep_lost_at_ms"] == 300
    assert_log_parseable(tmp_path / "s" / "frames.log", 300)


def test_two_runs_at_once_without_a_channel_do_not_mix(tmp_path: Path) -> None:
    kw = ("--profile", "staircase", "--duration", "1.2", "--seed", "7", "--transport", "unix",
          "--no-plot")
    e = env(tmp_path)
    a = start_hil("run", "etb", *kw, "--out", str(tmp_path / "a"), env=e)
    b = start_hil("run", "etb", *kw, "--out", str(tmp_path / "b"), env=e)
    ra, rb = a.communicate(timeout=120), b.communicate(timeout=120)
    assert a.returncode == 0 and b.returncode == 0, (ra, rb)
    alone, _ = run_scenario(tmp_path / "alone", profile="staircase", duration_s=1.2, seed=7)
    for d in ("a", "b"):
        m = json.loads((tmp_path / d / "metrics.json").read_text())
        assert m["rms_error_pct"] == alone["rms_error_pct"]
        assert m["frames_rejected"] == 0 and m["rx_filtered_ecu"] == 0
        assert payloads(tmp_path / d / "frames.log") == payloads(tmp_path / "alone" / "frames.log")
    cha = json.loads((tmp_path / "a" / "run_config.json").read_text())["channel"]
    chb = json.loads((tmp_path / "b" / "run_config.json").read_text())["channel"]
    assert cha != chb and f"channel {cha}" in ra[1]  # printed, so a logger can join it


def test_a_channel_with_a_member_on_it_is_refused_unless_shared(tmp_path: Path) -> None:
    os.environ["HIL_CAN_DIR"] = str(tmp_path / "can")
    other = UnixCanBus(channel="busy")
    try:
        r = hil("run", "etb", "--duration", "0.3", "--transport", "unix", "--channel", "busy",
                "--out", str(tmp_path / "o"), env=env(tmp_path))
        assert r.returncode == 2 and len(error_lines(r.stderr)) == 1
        assert "already has 1 member" in r.stderr and "--share-bus" in r.stderr
        assert not (tmp_path / "o" / "frames.log").exists()  # refused before anything ran

        def drain() -> None:
            while other.recv(0.0) is not None:
                pass

        notifier = can.Notifier(other, [lambda m: None])  # a reader that keeps up
        try:
            r = hil("run", "etb", "--duration", "0.3", "--transport", "unix", "--channel",
                    "busy", "--share-bus", "--no-plot", "--out", str(tmp_path / "o"),
                    env=env(tmp_path))
        finally:
            notifier.stop()
        assert r.returncode == 0, r.stderr
        drain()
    finally:
        other.shutdown()


@pytest.mark.parametrize("how", ["environment", "canrc"])
def test_python_can_configured_for_a_physical_bus_is_not_opened(tmp_path: Path,
                                                                how: str) -> None:
    home = tmp_path / "home"
    home.mkdir()
    e = env(tmp_path, HOME=str(home))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        e.pop(var, None)
    if how == "environment":
        e.update(CAN_INTERFACE="pcan", CAN_CHANNEL="PCAN_USBBUS1")
    else:
        (home / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = can0\n")
    out = tmp_path / "o"
    r = hil("run", "etb", "--duration", "0.3", "--no-plot", "--out", str(out), env=e)
    assert r.returncode == 0, r.stderr
    assert "never uses" in r.stderr  # the note says why it was not used
    cfg = json.loads((out / "run_config.json").read_text())
    assert cfg["interface"] == "unixcan" and cfg["channel"].startswith("hil-")


def test_a_failed_rerun_leaves_no_result_of_the_earlier_run(tmp_path: Path) -> None:
    out = tmp_path / "o"
    first = hil("run", "etb", "--duration", "0.5", "--transport", "unix", "--out", str(out),
                env=env(tmp_path))
    assert first.returncode == 0 and (out / "plot.png").exists(), first.stderr
    old_lines = len((out / "frames.log").read_text().splitlines())
    (out / "trace.parts").mkdir()  # the chunk files of a killed run
    (out / "trace.parts" / "angle_deg.f64").write_bytes(b"\0" * 64)
    again = hil("run", "etb", "--duration", "2.0", "--transport", "unix", "--no-plot",
                "--fault", "ecu-hang@0.2", "--out", str(out), env=env(tmp_path))
    assert again.returncode == 1, again.stderr
    assert not (out / "plot.png").exists()  # not drawn this time, and the old one is gone
    assert not (out / "trace.parts").exists()
    assert json.loads((out / "run_config.json").read_text())["faults"] == ["ecu-hang@0.2"]
    new_lines = assert_log_parseable(out / "frames.log")
    assert len(new_lines) != old_lines
    assert json.loads((out / "metrics.json").read_text())["error"]
