"""``hil replay`` and the campaign's replay scenarios, on a real short run's ``frames.log``: the
lockstep run is deterministic, so its plant-side frames replayed into a lone ECU give the ECU's
frames bit for bit; another calibration gives mismatches on the right message and signal, which
a generous tolerance accepts; bad logs give one clear line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.campaign.model import CampaignError, load_campaign
from hil.campaign.run import run_campaign
from hil.cli import main as hil_main
from hil.run.config import RunConfig
from hil.run.runner import run

GENEROUS = ("Duty=2", "CurrentFriction=1", "AdaptTraceP=2", "PreloadEst=0.01")


def _record(tmp_path_factory: pytest.TempPathFactory, target: str) -> Path:
    out = tmp_path_factory.mktemp(f"replay-{target}") / "run"
    run(RunConfig(target=target, duration_s=0.5, transport="virtual", out=str(out),
                  plot=False))
    return out / "frames.log"


@pytest.fixture(scope="module")
def etb_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory, "etb")


def _hil(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    status = hil_main(list(args))
    cap = capsys.readouterr()
    return status, cap.out, cap.err


def _one_error(status: int, err: str, needle: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err


def _ecu_lines(log: Path) -> list[str]:
    """The ETB_ECU's frames of a log, as id#data (0x101 and 0x200-0x203, 0x7E8)."""
    out = []
    for line in log.read_text().splitlines():
        frame = line.split()[2]
        if frame[:3] in ("101", "200", "201", "202", "203", "7E8"):
            out.append(frame)
    return out


def test_a_replay_of_a_real_run_reproduces_every_ecu_frame(etb_log: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    status, out, err = _hil(capsys, "replay", str(etb_log), "--target", "etb", "--out",
                            str(tmp_path))
    assert status == 0, out + err
    r = json.loads((tmp_path / "replay.json").read_text())
    s = r["summary"]
    assert r["cut"] == "sync" and s["replay_ticks"] == 500
    assert s["replay_frames_compared"] == s["replay_recorded_ecu_frames"] == 610
    assert s["replay_frames_equal"] == 610 and s["replay_mismatches"] == 0
    assert r["first_mismatches"] == [] and set(r["max_abs_diff"].values()) == {0.0}
    assert s["replay_final_state"] == "RUN" and s["replay_sync_rejected"] == 0
    # replayed.log is the recording's ECU frames, line for line
    assert _ecu_lines(tmp_path / "replayed.log") == _ecu_lines(etb_log)
    assert "frames compared 610, equal 610" in out


def test_without_the_sync_the_log_is_cut_by_its_timestamps(etb_log: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    log = tmp_path / "nosync.log"
    log.write_text("".join(ln + "\n" for ln in etb_log.read_text().splitlines()
                           if " 010#" not in ln))
    status, out, err = _hil(capsys, "replay", str(log), "--target", "etb", "--out",
                            str(tmp_path / "r"))
    assert status == 0, out + err
    r = json.loads((tmp_path / "r" / "replay.json").read_text())
    assert r["cut"] == "timestamp" and r["summary"]["replay_frames_equal"] == 610


def test_another_calibration_mismatches_and_a_tolerance_accepts_it(
        etb_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = _hil(capsys, "replay", str(etb_log), "--target", "etb", "--out",
                            str(tmp_path / "a"), "--set", "pos_bandwidth_hz=12")
    assert status == 1, out + err
    r = json.loads((tmp_path / "a" / "replay.json").read_text())
    s = r["summary"]
    assert s["replay_mismatches"] > 100 and s["replay_missing"] == s["replay_extra"] == 0
    first = r["first_mismatches"][:2]
    assert {m["message"] for m in first} == {"ETB_ACTUATION"}
    assert {m["signal"] for m in first} == {"ActuationCrc", "Duty"}
    assert r["mismatches_by_message"]["ETB_ACTUATION"] > 100
    assert 0.1 < r["max_abs_diff"]["Duty"] <= 2.0 and s["replay_max_diff_Duty"] > 0.1
    assert r["max_abs_diff"]["PositionPct"] == 0.0  # open loop: the plant's frames are replayed
    assert "MISMATCH" in out and "ETB_ACTUATION.Duty" in out

    tol = [a for t in GENEROUS for a in ("--signal-tol", t)]
    status, out, err = _hil(capsys, "replay", str(etb_log), "--target", "etb", "--out",
                            str(tmp_path / "b"), "--set", "pos_bandwidth_hz=12", *tol)
    assert status == 0, out + err
    r = json.loads((tmp_path / "b" / "replay.json").read_text())
    assert r["summary"]["replay_mismatches"] == 0
    assert "ETB_ACTUATION.ActuationCrc" in r["excluded_fields"]
    assert "ETB_STATUS.StatusCounter" in r["excluded_fields"]
    assert "left out of the comparison" in out

    # a tolerance too tight for Duty fails on Duty alone
    status, out, err = _hil(capsys, "replay", str(etb_log), "--target", "etb", "--out",
                            str(tmp_path / "c"), "--set", "pos_bandwidth_hz=12",
                            *[a for t in GENEROUS[1:] for a in ("--signal-tol", t)],
                            "--signal-tol", "ETB_ACTUATION.Duty=0.01")
    assert status == 1
    r = json.loads((tmp_path / "c" / "replay.json").read_text())
    assert {m["signal"] for m in r["first_mismatches"]} == {"Duty"}


def test_bad_input_is_one_error(etb_log: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    lines = etb_log.read_text().splitlines()
    no_ecu = tmp_path / "no_ecu.log"  # the ECU's frames cut out
    no_ecu.write_text("".join(ln + "\n" for ln in lines if ln.endswith(" T")))
    _one_error(*_hil(capsys, "replay", str(no_ecu), "--target", "etb", "--out",
                     str(tmp_path / "o"))[::2], "no frame of ETB_ECU")
    only_ecu = tmp_path / "only_ecu.log"  # the log cut to the ECU's frames
    only_ecu.write_text("".join(ln + "\n" for ln in lines if ln.endswith(" R")))
    _one_error(*_hil(capsys, "replay", str(only_ecu), "--target", "etb")[::2],
               "no input frame")
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join([*lines[:6], "(0.006) can0 12#zz", *lines[6:]]) + "\n")
    _one_error(*_hil(capsys, "replay", str(bad), "--target", "etb")[::2], "bad.log:7:")
    _one_error(*_hil(capsys, "replay", str(etb_log), "--target", "nope")[::2],
               "unknown target 'nope'")
    _one_error(*_hil(capsys, "replay", str(etb_log), "--target", "etb", "--signal-tol",
                     "Dutty=1")[::2], "did you mean Duty")
    _one_error(*_hil(capsys, "replay", str(etb_log), "--target", "etb", "--signal-tol",
                     "Duty=-1")[::2], "bad --signal-tol")


def test_ids_no_dbc_describes_are_counted_not_fatal(etb_log: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    lines = etb_log.read_text().splitlines()
    log = tmp_path / "foreign.log"
    log.write_text("\n".join([lines[0], "(0.000001) can0 5AA#0102", *lines[1:]]) + "\n")
    status, out, err = _hil(capsys, "replay", str(log), "--target", "etb", "--out",
                            str(tmp_path / "r"))
    assert status == 0, out + err
    r = json.loads((tmp_path / "r" / "replay.json").read_text())
    assert r["unknown_ids"] == {"0x5AA": 1} and r["summary"]["replay_frames_equal"] == 610


def test_a_campaign_with_replay_scenarios(etb_log: Path, tmp_path: Path) -> None:
    (tmp_path / "rec.log").write_text(etb_log.read_text())
    f = tmp_path / "c.toml"
    f.write_text("""
[campaign]
name = "replays"
[defaults]
target = "etb"
[[scenario]]
name = "same"
replay = "rec.log"
verdicts = ["replay_mismatches == 0", "replay_frames_compared == 610", "final_state == 'RUN'"]
[[scenario]]
name = "retuned"
replay = "rec.log"
sets = { pos_bandwidth_hz = 12 }
signal_tol = { Duty = 2.0, CurrentFriction = 1.0, AdaptTraceP = 2.0, PreloadEst = 0.01 }
verdicts = ["replay_mismatches == 0", "replay_max_diff_Duty <= 0.5"]
""")
    camp = load_campaign(f)
    results = run_campaign(camp, tmp_path / "out", jobs=2, stream=open("/dev/null", "w"))
    by = {s["name"]: s for s in results["scenarios"]}
    assert by["same"]["status"] == "passed", by["same"]["reason"]
    assert by["same"]["params"]["replay"] == str((tmp_path / "rec.log").resolve())
    assert by["retuned"]["status"] == "failed"
    assert [v["ok"] for v in by["retuned"]["verdicts"]] == [True, False]
    assert by["retuned"]["reason"].startswith("replay_max_diff_Duty <= 0.5: value 0.")
    assert (tmp_path / "out" / by["same"]["out_dir"] / "replay.json").is_file()


@pytest.mark.parametrize("body, needle", [
    ('replay = "missing.log"', "no such log"),
    ('replay = "rec.log"\nfaults = ["ecu-stop@0.1"]', "faults: a replay scenario takes none"),
    ('replay = "rec.log"\nsignal_tol = { Nope = 1 }',
     "signal_tol: signal tolerance: unknown signal 'Nope'"),
    ('profile = "step"\nsignal_tol = { Duty = 1 }', "only a replay scenario"),
])
def test_a_bad_replay_scenario_is_refused(tmp_path: Path, body: str, needle: str) -> None:
    (tmp_path / "rec.log").write_text("(0.000000) can0 101#00\n")
    f = tmp_path / "c.toml"
    f.write_text(f'[campaign]\nname = "x"\n[[scenario]]\nname = "s"\n{body}\n')
    with pytest.raises(CampaignError, match=needle):
        load_campaign(f)


def test_the_winch_replays_bit_for_bit(tmp_path_factory: pytest.TempPathFactory,
                                       tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    log = _record(tmp_path_factory, "winch")
    status, out, err = _hil(capsys, "replay", str(log), "--target", "winch", "--out",
                            str(tmp_path))
    assert status == 0, out + err
    s = json.loads((tmp_path / "replay.json").read_text())["summary"]
    assert s["replay_frames_compared"] == s["replay_frames_equal"] > 500
