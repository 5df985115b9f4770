"""Two targets on one bus (``hil run etb+winch``, ``hil.run.system``): no cross-talk (each member's
trace is bit for bit its trace alone), each ECU and plant filters the other's frames, the run
is deterministic across transports and repeats, the CAN FD bus keeps the 50 % budget, and the
golden trace holds."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from goldens import GOLDEN_DIR, SYSTEM_GOLDENS

from hil.run.config import RunConfig
from hil.run.runner import run
from hil.run.system import SystemConfig, run_system
from tests.clihelp import REPO, node_processes

PROFILES = {"etb": "staircase", "winch": "testcase"}
DURATION_S = 1.5


def system(out: Path, transport: str = "virtual", **kw: object) -> dict:
    sc = SystemConfig(members=["etb", "winch"], profiles=dict(PROFILES), duration_s=DURATION_S,
                      seed=5, transport=transport, out=str(out), plot=False, **kw)
    return run_system(sc)


def alone(out: Path, target: str) -> None:
    run(RunConfig(target=target, profile=PROFILES[target], duration_s=DURATION_S, seed=5,
                  transport="virtual", out=str(out), plot=False))


def traces_equal(a: Path, b: Path) -> bool:
    x, y = np.load(a / "trace.npz"), np.load(b / "trace.npz")
    return x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files)


def lines(path: Path) -> list[str]:
    """The log's lines without the channel (each run has its own)."""
    out = []
    for line in path.read_text().splitlines():
        ts, _, rest = line.partition(" ")
        out.append(ts + " " + rest.partition(" ")[2])
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    tmp = tmp_path_factory.mktemp("system")
    out = {"virtual": system(tmp / "v"), "unix": system(tmp / "u", "unix"), "tmp": tmp}
    for t in ("etb", "winch"):
        alone(tmp / f"alone_{t}", t)
    return out


def test_each_member_runs_as_it_runs_alone(runs: dict) -> None:
    tmp = runs["tmp"]
    for t in ("etb", "winch"):
        assert traces_equal(tmp / "v" / t, tmp / f"alone_{t}"), t
        assert traces_equal(tmp / "u" / t, tmp / f"alone_{t}"), t
        assert runs["virtual"]["members"][t]["final_state"] == "RUN"


def test_every_ecu_and_plant_filters_the_others_frames(runs: dict) -> None:
    """The ETB's plant dropped every frame of the winch ECU (its valve command among them),
    and the other way round; each ECU's acceptance filter dropped the other side's frames."""
    tmp = runs["tmp"]
    db = cantools.database.load_file(str(tmp / "v" / "bus.dbc"))
    sent_by: dict[str, int] = {"ETB_ECU": 0, "WINCH_ECU": 0}
    for msg in can.LogReader(str(tmp / "v" / "frames.log")):
        sender = db.get_message_by_frame_id(msg.arbitration_id).senders[0]
        if sender in sent_by:
            sent_by[sender] += 1
    ct = runs["virtual"]["cross_talk"]
    assert ct["etb"]["plant_filtered_foreign_ids"] == sent_by["WINCH_ECU"] > 1500
    assert ct["winch"]["plant_filtered_foreign_ids"] == sent_by["ETB_ECU"] > 1500
    assert ct["etb"]["ecu_filtered_foreign_ids"] > 0 and ct["winch"]["ecu_filtered_foreign_ids"] > 0
    for m in runs["virtual"]["members"].values():
        assert m["frames_rejected"] == 0 and m["second_sender_frames"] is None


def test_deterministic_across_transports_and_the_golden_trace(runs: dict) -> None:
    tmp = runs["tmp"]
    assert lines(tmp / "v" / "frames.log") == lines(tmp / "u" / "frames.log")
    file, kw = SYSTEM_GOLDENS["etb+winch"]
    assert kw["profiles"] == PROFILES and kw["duration_s"] == DURATION_S and kw["seed"] == 5
    assert lines(tmp / "v" / "frames.log") == lines(GOLDEN_DIR / file)


def test_can_fd_bus_keeps_the_budget(runs: dict) -> None:
    m = runs["virtual"]
    assert m["can_fd_data_bitrate"] == 5_000_000
    assert m["bus_load_dbc_pct"] <= 50.0 < m["bus_load_dbc_pct_classic"]
    assert m["bus_load_pct"] <= m["bus_load_dbc_pct"] + 0.5  # measured, on the log
    for msg in can.LogReader(str(runs["tmp"] / "v" / "frames.log")):
        assert msg.is_fd and msg.bitrate_switch


def test_classic_can_run_is_the_same_physics(tmp_path: Path, runs: dict) -> None:
    m = system(tmp_path / "c", fd_data_bitrate=None)
    assert m["bus_load_dbc_pct"] == m["bus_load_dbc_pct_classic"] > 50.0
    for t in ("etb", "winch"):
        assert traces_equal(tmp_path / "c" / t, runs["tmp"] / "v" / t)


def test_the_command_line_and_its_errors(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "etb+winch", "--duration",
                        "0.3", "--transport", "unix", "--profile", "winch=step",
                        "--set", "winch.dither_enable=0", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "[etb]" in r.stdout and "[winch]" in r.stdout and "CAN FD 1/5" in r.stdout
    cfg = RunConfig.load(tmp_path / "o" / "winch")
    assert cfg.profile == "step" and cfg.sets == {"dither_enable": "0"}
    assert cfg.bus_targets == ["etb"]
    assert node_processes(str(tmp_path)) == []
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "etb+winch", "--mode",
                        "realtime", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "lockstep only" in r.stderr
