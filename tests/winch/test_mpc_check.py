"""The MPC's solves against the float reference (``hil.winch.mpc_check``, issue 11, item 5):
short lockstep runs report ``mpc_iters``, ``mpc_solves`` and the cost gap of the sampled solves;
a PID run reports None; the gap function fails a wrong solution; the float QP rebuilt from the
calibration is the ECU's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from firmware.common.blocks.fgm import rate_box
from firmware.winch.calibration import build_calibration, resolve
from firmware.winch.mpc_design import Z_FRAC, solve_float
from hil.run.config import RunConfig
from hil.run.runner import run
from hil.winch.mpc_check import (
    KEYS,
    SAMPLE_EVERY,
    SAMPLES_FILE,
    MpcReference,
    mpc_metrics,
    qp_digest,
    read_samples,
)

MPC = {"winch_controller": "mpc"}
RUN_S = 3.0
# what a short run's sampled solves must stay within: the relative cost gap (20 iterations give
# about 0.02 here; 80 give 1e-4) and the first move's error (7 mV here)
GAP_OK = (-1e-9, 0.1)
U0_ERR_OK_V = 0.02


def winch(out: Path, sets: dict, duration_s: float = RUN_S) -> dict:
    return run(RunConfig(target="winch", profile="testcase", duration_s=duration_s,
                         transport="virtual", sets=dict(sets), out=str(out), plot=False))


def solve_ok(gap: float, u0_err_v: float) -> bool:
    """The acceptance the run test applies to its samples."""
    return GAP_OK[0] <= gap <= GAP_OK[1] and abs(u0_err_v) <= U0_ERR_OK_V


@pytest.fixture(scope="module")
def mpc_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("mpc") / "run"
    return winch(out, MPC), out


def test_an_mpc_run_reports_its_solves_against_the_float_optimum(
        mpc_run: tuple[dict, Path]) -> None:
    """3 s of the test case: a solve every 10 ms once in RUN, every 100th one sampled, each
    within a small relative cost gap of the float64 optimum in the same box; the applied move
    within a few mV of the optimum's."""
    m, out = mpc_run
    assert m["final_state"] == "RUN"
    assert m["mpc_iters"] == 20 == build_calibration(MPC).mpc.iters
    assert 280 <= m["mpc_solves"] <= RUN_S * 100
    assert m["mpc_cost_samples"] == m["mpc_solves"] // SAMPLE_EVERY > 0
    assert m["mpc_cost_skipped"] == 0
    assert m["mpc_cost_gap_rel_median"] <= m["mpc_cost_gap_rel_max"]
    assert solve_ok(m["mpc_cost_gap_rel_median"], 0.0)
    assert solve_ok(m["mpc_cost_gap_rel_max"], m["mpc_u0_err_max_v"])
    lines = read_samples(out / SAMPLES_FILE)
    assert [r["kind"] for r in lines] == (["qp"] + ["solve"] * m["mpc_cost_samples"]
                                          + ["cost", "end"])
    assert lines[-1]["solves"] == m["mpc_solves"]
    assert set(KEYS) <= set(json.loads((out / "metrics.json").read_text()))
    # the solve ticks' cost, timed by the driver around each tick (3 s: no prediction yet)
    assert lines[-2]["solve"]["tick_n"] + lines[-2]["solve_predict"]["tick_n"] == m["mpc_solves"]
    assert 0 < m["mpc_solve_tick_p50_us"] <= m["mpc_solve_tick_p99_us"] <= m[
        "mpc_solve_tick_max_us"]
    assert m["predict_tick_p50_us"] is None  # the predictor's first transform is at 12.8 s


def test_more_iterations_close_the_gap(tmp_path: Path, mpc_run: tuple[dict, Path]) -> None:
    """The same run with 80 iterations a solve: the calibration's count is reported, and its
    solves sit closer to the optimum than the 20-iteration run's."""
    m = winch(tmp_path / "i80", {**MPC, "mpc_iters": 80})
    assert m["mpc_iters"] == 80
    assert GAP_OK[0] <= m["mpc_cost_gap_rel_max"] < 0.1 * mpc_run[0]["mpc_cost_gap_rel_max"]


def test_a_pid_run_has_the_keys_none_and_no_stale_samples(tmp_path: Path) -> None:
    """A PID run into a folder that holds an MPC run's samples: they are removed with the
    other results, and every MPC key is None."""
    out = tmp_path / "pid"
    out.mkdir()
    (out / SAMPLES_FILE).write_text('{"kind": "end", "solves": 7}\n')
    m = winch(out, {}, 1.0)
    assert not (out / SAMPLES_FILE).exists()
    assert all(m[k] is None for k in KEYS)


# ------------------------------------------------------------------------------ break-check
def test_the_gap_fails_a_wrong_solution(mpc_run: tuple[dict, Path]) -> None:
    """The gap function on the run's recorded solves: it gives what ``metrics.json`` says; the
    float optimum rounded to Q20 passes with almost no gap; a recorded z that is wrong (another
    solve's, all zero, in Q16 instead of Q20, negated, every move 50 mV off, the first one
    100 mV off) fails the run test's acceptance."""
    m, out = mpc_run
    ref = MpcReference(resolve(MPC))
    solves = [r for r in read_samples(out / SAMPLES_FILE) if r["kind"] == "solve"]
    results = [ref.gap(r["theta"], r["z"]) for r in solves]
    assert max(g for g, _ in results) == m["mpc_cost_gap_rel_max"]
    assert max(abs(e) for _, e in results) == m["mpc_u0_err_max_v"]
    assert all(solve_ok(g, e) for g, e in results)
    mv = 2**Z_FRAC // 1000
    for i, r in enumerate(solves):
        theta, z = r["theta"], r["z"]
        lo, hi = ref_box(ref, theta)
        z_star = solve_float(ref.qp, np.asarray(theta, dtype=float) / 2**16, lo, hi)
        g, e = ref.gap(theta, [int(round(x * 2**Z_FRAC)) for x in z_star])
        assert 0 <= g < 1e-6 and abs(e) < 1e-6
        bad = {"another solve's": solves[(i + 1) % len(solves)]["z"], "zero": [0] * len(z),
               "Q16": [v >> 4 for v in z], "negated": [-v for v in z],
               "every move + 50 mV": [v + 50 * mv for v in z],
               "u0 + 100 mV": [z[0] + 100 * mv] + z[1:]}
        for what, zb in bad.items():
            assert not solve_ok(*ref.gap(theta, zb)), what


def ref_box(ref: MpcReference, theta_q: list[int]) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = rate_box(ref.fgm, theta_q[1] << 4, ref.du_max_q20)
    return np.asarray(lo) / 2**Z_FRAC, np.asarray(hi) / 2**Z_FRAC


@pytest.mark.parametrize("sets", [
    {}, {"mpc_iters": 50, "mpc_du_max_v": 0.5},
    {"model_tau_s": 0.056, "model_gain_rps_per_v": 1.86},
    {"mpc_np_steps": 30, "mpc_nc_steps": 5, "mpc_lam_per_v2": 0.1}, {"u_max_v": 2.5},
])
def test_the_float_qp_rebuilt_from_the_calibration_is_the_ecus(sets: dict) -> None:
    """``calibration.mpc_spec`` builds the QP from the calibration as the firmware's calibration
    does: its fixed-point data are the ECU's (if the calibration's mapping changes, this
    fails, and the metrics would skip every sample rather than compare another QP)."""
    values = resolve({**MPC, **sets})
    cal = build_calibration(values)
    ref = MpcReference(values)
    assert ref.qp.fgm == cal.mpc
    assert ref.digest == qp_digest(cal.mpc, cal.mpc_du_max_q20)


def test_samples_of_another_qp_are_skipped_and_a_torn_line_is_dropped(
        tmp_path: Path, mpc_run: tuple[dict, Path]) -> None:
    """Samples under another QP's digest (a reboot into another calibration) are counted in
    ``mpc_cost_skipped``, not compared; a crash's half-written last line is left out."""
    _, out = mpc_run
    lines = (out / SAMPLES_FILE).read_text().splitlines()
    header = json.loads(lines[0])
    header["qp"] = "0000000000000000"
    (tmp_path / SAMPLES_FILE).write_text("\n".join([json.dumps(header), *lines[1:-1],
                                                    lines[-1][:7]]) + "\n")
    m = mpc_metrics(tmp_path, resolve(MPC))
    solves = [json.loads(x) for x in lines if '"kind":"solve"' in x]
    assert m["mpc_cost_skipped"] == len(solves) and m["mpc_cost_samples"] == 0
    assert m["mpc_cost_gap_rel_max"] is None
    assert m["mpc_solves"] == solves[-1]["solve"]  # no end line: the last sample
