"""Whole winch runs through the HIL (``hil.run.runner.run``, virtual transport, lockstep): the PID's
tracking against the paper's figures, what the corrections are worth, and each fault's
documented ECU reaction."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.run.config import RunConfig
from hil.run.results import load_trace
from hil.run.runner import run


def winch(tmp: Path, name: str, profile: str = "testcase", duration_s: float = 4.0,
          sets: dict | None = None, faults: list[str] | None = None) -> dict:
    cfg = RunConfig(target="winch", profile=profile, duration_s=duration_s, transport="virtual",
                    sets=dict(sets or {}), faults=list(faults or []), out=str(tmp / name),
                    plot=False)
    return run(cfg)


# ---------------------------------------------------------------------------- tracking
@pytest.fixture(scope="module")
def tracking(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """30 s of each reference (the metric from 10 s on), the PID with every correction and
    without the gain and dead-band corrections, and the MPC."""
    tmp = tmp_path_factory.mktemp("tracking")
    mpc = {"winch_controller": "mpc"}
    return {
        "testcase": winch(tmp, "tc", "testcase", 30.0),
        "benchmark": winch(tmp, "bm", "benchmark", 30.0),
        "testcase_mpc": winch(tmp, "tcm", "testcase", 30.0, mpc),
        "benchmark_mpc": winch(tmp, "bmm", "benchmark", 30.0, mpc),
        "testcase_no_gain": winch(tmp, "tcg", "testcase", 30.0, {"gain_correction_enable": 0}),
        "testcase_raw": winch(tmp, "tcr", "testcase", 30.0, {"linearize_enable": 0}),
    }


def test_pid_tracks_within_the_papers_pid_figures(tracking: dict[str, dict]) -> None:
    assert tracking["testcase"]["track_err_std_cm"] <= 2.11  # paper, experiment
    assert tracking["benchmark"]["track_err_std_cm"] <= 2.4
    for m in tracking.values():
        assert m["final_state"] == "RUN" and m["metric_ticks"] >= 19_000


def test_the_mpc_tracks_within_1_2_cm_and_better_than_the_pid(tracking: dict[str, dict]) -> None:
    """The MPC (the calibration's model, the delay line's 0.2 s preview, no heave prediction
    yet) on both records: under issue 11's 1.2 cm and below the PID on each."""
    for ref in ("testcase", "benchmark"):
        mpc, pid = tracking[f"{ref}_mpc"], tracking[ref]
        assert mpc["final_state"] == "RUN" and mpc["dtcs"] == []
        assert mpc["track_err_std_cm"] <= 1.2
        assert mpc["track_err_std_cm"] < 0.6 * pid["track_err_std_cm"]


def test_mpc_runs_repeat_bit_for_bit(tmp_path: Path) -> None:
    """Lockstep with the MPC: two runs of the same scenario, on virtual and on unix, give the
    same trace."""
    traces = []
    for i, transport in enumerate(("virtual", "virtual", "unix")):
        cfg = RunConfig(target="winch", profile="testcase", duration_s=3.0,
                        transport=transport, sets={"winch_controller": "mpc"},
                        out=str(tmp_path / f"r{i}"), plot=False)
        run(cfg)
        with np.load(tmp_path / f"r{i}" / "trace.npz") as z:
            traces.append({k: z[k] for k in z.files})
    for other in traces[1:]:
        assert all(np.array_equal(traces[0][k], other[k]) for k in traces[0])


def test_the_corrections_are_worth_it(tracking: dict[str, dict]) -> None:
    """Linearization (dead-band and gain correction) on vs off: clearly lower with it. The gain
    correction alone changes nothing on a heave reference: it acts beyond the knee (1.68 V =
    3 rps = 4.2 m/s of line), which the test case (0.5 rps at most) never reaches; the
    characterization's ramps show it (test_winch_characterize)."""
    std = {k: m["track_err_std_cm"] for k, m in tracking.items()}
    assert std["testcase_raw"] > 3.0 * std["testcase"]
    assert std["testcase_no_gain"] == pytest.approx(std["testcase"], rel=0.02)


def test_a_step_is_followed_without_limp(tmp_path: Path) -> None:
    m = winch(tmp_path, "step", "step", 12.0)
    tr = load_trace(tmp_path / "step")
    pos = np.asarray(tr["pos_rev"])
    want = 0.5 / (np.pi * 0.446)
    assert m["final_state"] == "RUN"
    assert pos[-1] == pytest.approx(want, abs=0.005)  # the integral removes the offset


# ---------------------------------------------------------------------------- faults
@pytest.mark.parametrize(("fault", "dtc", "limp"), [
    ("sensor-drop:50@2", "ENCODER_TIMEOUT", True),
    ("plant-stop@2", "ENCODER_TIMEOUT", True),
    ("crc-corrupt:3@2", None, False),  # three bad frames: rejected, held, ridden through
    ("counter-repeat-every:2@2", "ENCODER_E2E", True),
    ("encoder-jump:2000@2", "ENCODER_PLAUSIBILITY", True),
    ("encoder-jump:40@2", None, False),  # 40 counts in 1 ms = 9.8 rps: a possible move
    ("load-step:5000@2", None, False),  # a disturbance the PID rejects
    ("load-step:25000@2", "LINE_OVERLOAD", True),
    ("spool-stuck:30@2", None, False),  # a short stick is ridden through
    ("spool-stuck:3000@4", "TRACKING_DEVIATION", True),  # the heave moves on: 0.3 rev off
])
def test_fault_reactions(tmp_path: Path, fault: str, dtc: str | None, limp: bool) -> None:
    m = winch(tmp_path, "f", "sine", 8.0, faults=[fault])
    names = [d["dtc"] for d in m["dtcs"]]
    if dtc is None:
        assert names == [] and m["final_state"] == "RUN", (fault, names)
    else:
        assert names[0] == dtc, (fault, names)
        assert (m["final_state"] == "LIMP") == limp
    if limp:
        tr = load_trace(tmp_path / "f")
        state = np.asarray(tr["ecu_state"])
        valve = np.asarray(tr["valve_v"])
        after = state == 2
        # LIMP: the valve at its neutral, inside the dead band (no dither)
        assert np.all(np.abs(valve[after][20:] - (4.37 + 7.12) / 2) < 1e-3)


def _error_cm(rundir: Path) -> np.ndarray:
    """Tracking error per tick, cm of line (the metric's: set point delayed 200 ms)."""
    tr = load_trace(rundir)
    sp, pos = np.asarray(tr["sp_rev"]), np.asarray(tr["pos_rev"])
    return (np.concatenate([np.zeros(200), sp[:-200]]) - pos) * np.pi * 44.6


def test_load_step_is_a_disturbance_the_pid_rejects(tmp_path: Path) -> None:
    """5000 N more on the line: the motor's leakage grows with the pressure (88 bar more) and
    it slows; the PID takes the error out within a few seconds."""
    winch(tmp_path, "b", "sine", 16.0)
    winch(tmp_path, "h", "sine", 16.0, faults=["load-step:5000@11"])
    tension = np.asarray(load_trace(tmp_path / "h")["tension_n"])
    assert tension[12_000] == pytest.approx(5000, abs=50)
    extra = np.abs(_error_cm(tmp_path / "h") - _error_cm(tmp_path / "b"))
    assert extra[11_000:12_000].max() > 0.5  # it shows ...
    assert extra[15_000:].max() < 0.2  # ... and is rejected


@pytest.mark.parametrize("name", ["winch", "winch_mpc"])
def test_golden_trace(tmp_path: Path, name: str) -> None:
    """Regenerate on purpose only: python tools/regen_golden.py NAME (and say why in the
    commit). ``winch_mpc`` runs the MPC with the heave prediction in its preview."""
    from goldens import GOLDEN_DIR, GOLDENS

    file, kw = GOLDENS[name]
    run(RunConfig(transport="virtual", out=str(tmp_path / "g"), plot=False, **kw))

    def payloads(p: Path) -> list[tuple[str, str]]:
        return [tuple(line.split()[2].split("#", 1)) for line in p.read_text().splitlines()]

    assert payloads(tmp_path / "g" / "frames.log") == payloads(GOLDEN_DIR / file)


def test_cantools_decodes_the_winch_log_and_the_fd_system_log(tmp_path: Path) -> None:
    """``cantools decode D/bus.dbc < D/frames.log`` decodes every frame of a winch run, and of
    a CAN FD run of both targets (candump FD lines, ``##``)."""
    import re
    import subprocess
    import sys

    from hil.run.system import SystemConfig, run_system

    winch(tmp_path, "w", "step", 0.5)
    run_system(SystemConfig(members=["etb", "winch"], duration_s=0.3, transport="virtual",
                            out=str(tmp_path / "s"), plot=False))
    for d, needle in ((tmp_path / "w", "EncoderCount: "), (tmp_path / "s", "ValveVoltage: ")):
        log = (d / "frames.log").read_text().splitlines()
        r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(d / "bus.dbc")],
                           input="\n".join(log) + "\n", capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        assert "Unknown frame id" not in r.stdout
        assert len(re.findall(r" ::", r.stdout)) == len(log)
        assert needle in r.stdout and "EcuState: RUN" in r.stdout
