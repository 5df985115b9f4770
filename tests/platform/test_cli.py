"""The command line as a user meets it: bad input, Ctrl-C, and the log with standard tools."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def hil(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, env=env)


def _env(tmp_path: Path, **extra: str) -> dict:
    env = dict(os.environ, HIL_CAN_DIR=str(tmp_path / "can"))
    env.update(extra)
    return env


def _children_of(pid: int) -> list[int]:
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


@pytest.mark.parametrize("args,needle", [
    (["--profile", "bogus"], "unknown profile 'bogus'"),
    (["--profile-csv", "MISSING.csv"], "MISSING.csv"),
    (["--transport", "carrier-pigeon"], "carrier-pigeon"),
    (["--transport", "socketcan"], "socketcan"),
    (["--set", "no_such_param=1"], "no_such_param"),
    (["--set", "pos_bandwidth_hz=abc"], "not a number"),
    (["--set", "duty_max=7"], "out of range"),
    (["--set", "pos_bandwidth_hz=0.5", "--set", "pos_phase_margin_deg=30",
      "--set", "pos_loop_delay_ms=0"], "too slow"),  # refused by the derived build
    (["--fault", "meteor@1"], "unknown fault"),
    (["--fault", "crc-corrupt@1"], "needs a value"),
    (["--mode", "warp"], "unknown mode"),
    (["--compensation", "magic"], "unknown compensation"),
])
def test_bad_input_is_one_clear_line(tmp_path, args, needle):
    if args[:2] == ["--transport", "socketcan"] and Path("/sys/class/net/vcan0").exists():
        pytest.skip("this host has vcan0")
    r = hil("run", "etb", "--duration", "0.1", "--out", str(tmp_path / "o"), *args,
            env=_env(tmp_path))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.stderr


def test_malformed_csv_and_missing_dbc(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,setpoint_pct\n0,10\n0.5,abc\n")
    r = hil("run", "etb", "--profile-csv", str(bad), "--out", str(tmp_path / "o"),
            env=_env(tmp_path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bad.csv:3" in r.stderr
    r = hil("run", "etb", "--out", str(tmp_path / "o"),
            env=_env(tmp_path, HIL_DBC_DIR=str(tmp_path / "nowhere")))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "DBC" in r.stderr


def test_csv_profile_runs_and_log_decodes_with_cantools(tmp_path):
    csv = tmp_path / "p.csv"
    csv.write_text("t_s,setpoint_pct\n0,10\n0.4,10\n0.6,60\n1.0,60\n")
    out = tmp_path / "o"
    r = hil("run", "etb", "--profile-csv", str(csv), "--duration", "1.0", "--transport",
            "unix", "--channel", "clitest", "--out", str(out), env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "rms_error_pct" in r.stdout and str(out) in r.stdout
    assert (out / "plot.png").stat().st_size > 20_000
    m = json.loads((out / "metrics.json").read_text())  # the children ran width-checked
    assert m["width_checked"] is True and m["width_violations"] == []
    head = "\n".join((out / "frames.log").read_text().splitlines()[:40]) + "\n"
    d = subprocess.run([sys.executable, "-m", "cantools", "decode", str(REPO / "dbc/etb.dbc")],
                       input=head, capture_output=True, text=True, timeout=60)
    assert d.returncode == 0
    assert "ETB_SENSORS(" in d.stdout and "Tps1Raw:" in d.stdout
    assert "THROTTLE_DEMAND(" in d.stdout and "DemandPct: 10.0 %" in d.stdout


def test_ctrl_c_stops_everything_and_flushes_the_log(tmp_path):
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "etb", "--profile", "sine",
                          "--duration", "120", "--transport", "unix", "--channel", "ctrlc",
                          "--out", str(out)], cwd=REPO, env=_env(tmp_path),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "frames.log"
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and not (log.exists() and log.stat().st_size > 50_000):
        time.sleep(0.2)
    kids = _children_of(p.pid)
    assert len(kids) == 2
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode != 0 and "interrupted" in err and "Traceback" not in err
    for k in kids:
        assert not Path(f"/proc/{k}").exists() or "zombie" in Path(f"/proc/{k}/status").read_text()
    lines = log.read_text().splitlines()
    assert len(lines) > 1000
    assert all(ln.startswith("(") and "#" in ln for ln in lines)  # no torn last line
    assert (out / "metrics.json").exists()
    assert not list((tmp_path / "can").glob("**/*.sock"))  # no stale sockets


def test_bench_prints_one_json_with_every_part_and_its_targets(tmp_path: Path) -> None:
    """``hil bench``: lockstep on unix and on virtual, the in-process breakdown, a realtime run,
    the load before and after, and each target with its value and a ``met`` flag (never
    asserted: a loaded host is a fact to record). Short runs: this checks the shape, not speed."""
    r = hil("bench", "--duration", "0.5", "--realtime-duration", "0.5", "--rt", "off", "--out",
            str(tmp_path / "b"), "--winch-duration", "0.2", env=_env(tmp_path), timeout=600)
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert b["lockstep"]["transport"] == "unixcan"
    assert b["lockstep_virtual"]["transport"] == "virtual"
    for run in (b["lockstep"], b["lockstep_virtual"], b["lockstep_estimator_off"],
                b["lockstep_adaptive"]):
        assert run["realtime_factor"] > 0 and run["task_1ms_median_us"] > 0
    assert {"adaptive_task_1ms_median_us", "adaptive_lockstep_realtime_factor"} <= set(
        b["targets"])
    parts = b["breakdown"]["parts_us_per_tick"]
    assert {"ecu_firmware_tick", "plant_physics", "codec_encode", "frame_log"} <= set(parts)
    assert all(v >= 0 for v in parts.values())
    assert b["breakdown"]["unix_us_per_tick"] == pytest.approx(
        1000 / b["lockstep"]["realtime_factor"], rel=0.01)
    assert b["breakdown"]["virtual_us_per_tick"] == pytest.approx(
        1000 / b["lockstep_virtual"]["realtime_factor"], rel=0.01)
    assert "realtime_rt_off" in b and "realtime" not in b
    assert b["host_floor"]["ecu"]["late_n"] > 0 and "coincident_stalls" in b["host_floor"]
    assert "host_floor_periods_lost_ecu_cpu" in b["targets"]
    assert b["winch_tick_us"]["pid"]["ticks"] > 0 and b["winch_tick_us"]["mpc"]["solves"] > 0
    assert "winch_mpc_solve_tick_p99_us" in b["targets"]
    assert isinstance(b["winch_realtime"]["mpc_misses_le_pid"], bool)
    assert "winch_realtime_mpc_misses_le_pid" in b["targets"]
    assert b["realtime_rt_off"]["rt_means"] is not None
    assert len(b["machine"]["load_average"]) == 3 and len(b["machine"]["load_average_after"]) == 3
    for t in b["targets"].values():
        assert isinstance(t["met"], bool) and "target" in t


def test_bench_only_winch_tick_runs_that_part_alone(tmp_path: Path) -> None:
    """``hil bench --only winch-tick``: the winch's tick cost, PID and MPC, and its target;
    no run of the other parts (no output folder)."""
    r = hil("bench", "--only", "winch-tick", "--winch-duration", "0.2", "--out",
            str(tmp_path / "b"), env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert set(b) == {"winch_tick_us", "machine", "targets"}
    w = b["winch_tick_us"]
    assert w["pid"]["median"] > 0 and w["mpc"]["solve_tick_median"] > 0
    assert set(b["targets"]) == {"winch_mpc_solve_tick_p99_us"}
    assert not (tmp_path / "b").exists()


def test_bench_only_winch_realtime_runs_the_pid_and_the_mpc_in_real_time(tmp_path: Path) -> None:
    """``hil bench --only winch-realtime``: both controllers in real time, their misses side by
    side and the comparison as a target (its value recorded, never asserted)."""
    from hil.bench.benchmark import parts

    usage = hil("bench", "--help", env=_env(tmp_path)).stdout
    assert "{" + ",".join(("all", *parts())) + "}" in usage  # every part, and only those
    r = hil("bench", "--only", "winch-realtime", "--realtime-duration", "0.5", "--out",
            str(tmp_path / "b"), env=_env(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert set(b) == {"winch_realtime", "machine", "targets"}
    w = b["winch_realtime"]
    for c in ("pid", "mpc"):
        assert w[c]["deadline_misses_ecu"] is not None and w[c]["rt_means"] is not None
    assert w["mpc_misses_le_pid"] == (w["mpc"]["deadline_misses_ecu"]
                                      <= w["pid"]["deadline_misses_ecu"])
    assert set(b["targets"]) == {"winch_realtime_mpc_misses_le_pid"}


def test_bench_only_realtime_runs_the_host_floor_and_the_throttle_in_real_time(
        tmp_path: Path) -> None:
    """``hil bench --only realtime``: the bare loop on each node's CPU, then the throttle's
    realtime run, the floor's lost periods beside the run's targets."""
    r = hil("bench", "--only", "realtime", "--rt", "auto", "--realtime-duration", "0.5",
            "--out", str(tmp_path / "b"), env=_env(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr
    b = json.loads(r.stdout)
    assert set(b) == {"host_floor", "realtime", "machine", "targets"}
    assert {"host_floor_periods_lost_ecu_cpu", "realtime_deadline_misses_ecu"} <= set(
        b["targets"])
    for role in ("ecu", "plant"):
        assert b["host_floor"][role]["late_n"] > 0
        assert b["host_floor"][role]["rt_means"] is not None
    assert b["realtime"]["deadline_misses_ecu"] is not None


@pytest.mark.parametrize("plot", [True, False])
def test_the_results_line_names_the_files_written(tmp_path: Path, plot: bool) -> None:
    out = tmp_path / "o"
    r = hil("run", "etb", "--duration", "0.1", "--transport", "virtual", "--out", str(out),
            *([] if plot else ["--no-plot"]), env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("results in"))
    assert ("plot.png" in line) is plot is (out / "plot.png").exists()
    assert "timing.png" not in line  # lockstep
