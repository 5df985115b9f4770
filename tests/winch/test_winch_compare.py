"""The PID | MPC comparison: ``hil.winch.plot.plot_compare`` (and ``hil plot-compare``) on two
short runs, its one-line refusals, and ``hil/winch/table.py --mpc``'s verdicts and process
pool."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main as hil_main
from hil.errors import RunError
from hil.run.config import RunConfig
from hil.run.runner import run
from hil.winch import table as wt
from hil.winch.plot import plot_compare


def _short(out: Path, sets: dict | None = None) -> Path:
    run(RunConfig(target="winch", profile="testcase", duration_s=3.0, transport="virtual",
                  sets=dict(sets or {}), out=str(out), plot=False))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("compare")
    return _short(tmp / "pid"), _short(tmp / "mpc", {"winch_controller": "mpc"})


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plot_compare_draws_both_runs_on_one_scale(runs: tuple[Path, Path],
                                                   tmp_path: Path) -> None:
    pid, mpc = runs
    out = tmp_path / "sub" / "pid_vs_mpc.png"
    fig = plot_compare(pid, mpc, out)
    assert _png_size(out) == (1600, 1000)
    top_pid, top_mpc, err_pid, err_mpc = fig.axes  # the four panels, row by row
    stds = [json.loads((d / "metrics.json").read_text())["track_err_std_cm"] for d in runs]
    assert top_pid.get_title("left").startswith(f"PID: tracking error std {stds[0]:.2f} cm")
    assert top_mpc.get_title("left").startswith(f"MPC: tracking error std {stds[1]:.2f} cm")
    assert top_pid.get_ylim() == top_mpc.get_ylim()
    assert err_pid.get_ylim() == err_mpc.get_ylim()
    assert err_pid.get_ylabel() == "error [rev]"
    assert [len(ax.child_axes) for ax in fig.axes] == [1, 1, 1, 1]  # heave m, error cm


def test_the_command_writes_it_and_refuses_a_bad_folder_in_one_line(
        runs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pid, mpc = runs
    out = tmp_path / "cmp.png"
    assert hil_main(["plot-compare", str(pid), str(mpc), "--out", str(out)]) == 0
    assert _png_size(out) == (1600, 1000)
    assert capsys.readouterr().out.startswith(f"wrote {out} (PID: tracking error std")
    assert hil_main(["plot-compare", str(tmp_path / "nope"), str(mpc),
                     "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {tmp_path / 'nope'}: no such run folder\n"
    assert not (tmp_path / "x.png").exists()


def test_bad_folders_are_refused_with_one_line(runs: tuple[Path, Path], tmp_path: Path) -> None:
    pid, mpc = runs
    empty = tmp_path / "empty"
    empty.mkdir()
    etb = tmp_path / "etb"
    etb.mkdir()
    RunConfig(target="etb").save(etb)
    no_trace = tmp_path / "no_trace"
    no_trace.mkdir()
    shutil.copy(pid / "run_config.json", no_trace)
    other = tmp_path / "benchmark"
    shutil.copytree(mpc, other)
    cfg = json.loads((other / "run_config.json").read_text())
    (other / "run_config.json").write_text(json.dumps({**cfg, "profile": "benchmark"}))
    cases = [
        (tmp_path / "nope", "no such run folder"),
        (pid / "trace.npz", "not a run folder \\(a file\\)"),
        (empty, "not a run folder \\(no run_config.json"),
        (etb, "a etb run, not a winch run"),
        (no_trace, "no readable trace"),
    ]
    for folder, message in cases:
        with pytest.raises(RunError, match=message) as exc:
            plot_compare(folder, mpc, tmp_path / "x.png")
        assert "\n" not in str(exc.value)
    with pytest.raises(RunError, match="track different references"):
        plot_compare(pid, other, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------- the table's verdicts


def _ref(profile: str) -> wt.Reference:
    return next(r for r in wt.references() if r.profile == profile)


def test_verdicts_on_synthetic_numbers() -> None:
    assert wt.verdicts(2.0, 1.0, paper=True) == (True, True)
    assert wt.verdicts(2.0, wt.MPC_LIMIT_CM, paper=True) == (True, True)  # "<=" 1.2 cm
    assert wt.verdicts(2.0, 1.25, paper=True) == (False, True)
    assert wt.verdicts(1.0, 1.1, paper=True) == (True, False)  # under 1.2 but worse
    assert wt.verdicts(1.0, 1.0, paper=False) == (None, False)  # equal is not better
    assert wt.verdicts(3.0, 2.5, paper=False) == (None, True)  # no 1.2 cm off the paper
    assert wt.verdicts(None, 0.5, paper=True) == (False, False)  # a failed run fails
    assert wt.verdicts(2.0, None, paper=False) == (None, False)


def test_a_row_passes_only_if_each_of_its_verdicts_does() -> None:
    tc, sea = _ref("testcase"), _ref("jonswap")
    assert tc.paper and not sea.paper
    assert wt.row_passes(wt.Row(tc, 1.6, 0.6))
    assert not wt.row_passes(wt.Row(tc, 1.6, 1.3))  # above 1.2 cm
    assert not wt.row_passes(wt.Row(tc, 0.5, 0.6))  # worse than the PID
    assert wt.row_passes(wt.Row(sea, 3.0, 2.0))  # 2 cm is fine off the paper's records
    assert not wt.row_passes(wt.Row(sea, 2.0, 3.0))
    lines = wt.mpc_table([wt.Row(tc, 1.6, 0.8), wt.Row(sea, 2.0, 3.0)])
    assert lines[2] == "| test case | 1.60 | 0.80 | 0.50 | 2.11 / 1.67 | pass | pass |"
    assert lines[3].endswith("| 2.00 | 3.00 | 1.50 | - | - | FAIL |")


def test_the_references_hold_every_sea_state_once() -> None:
    refs = wt.references()
    assert [r.profile for r in refs] == ["testcase", "benchmark"] + ["jonswap"] * len(
        wt.SEA_STATES)
    assert [(r.profile_args["hs_m"], r.profile_args["tp_s"], r.seed)
            for r in refs[2:]] == list(wt.SEA_STATES)
    assert len({r.key for r in refs}) == len(refs)


def test_two_runs_at_once_on_unix_do_not_collide(tmp_path: Path) -> None:
    """The table's pool: two runs in two processes at once, each on its own unixcan channel,
    give the traces of one run alone (lockstep is bit-identical)."""
    jobs = [wt.Job(f"r{i}", "testcase", {}, 0, {}, 1.0) for i in range(2)]
    res = wt.run_all(jobs, str(tmp_path / "pool"), "unix", 2)
    assert all(r.error is None and r.std_cm is not None for r in res.values())
    alone = wt.run_job(wt.Job("alone", "testcase", {}, 0, {}, 1.0), str(tmp_path), "virtual")
    assert res["r0"].std_cm == res["r1"].std_cm == alone.std_cm
    channels = {json.loads((tmp_path / "pool" / j.name / "metrics.json").read_text())["channel"]
                for j in jobs}
    assert len(channels) == 2
    with np.load(tmp_path / "pool" / "r0" / "trace.npz") as a, \
            np.load(tmp_path / "pool" / "r1" / "trace.npz") as b:
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
