"""Calibration files (``hil params --toml``, ``hil run --cal``): the one format a calibration
travels in. Round trip, precedence under ``--set`` and the target options, and bad files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from canlayer.params import CalibrationError
from hil.calfile import read_calibration, to_toml
from hil.targets import get_target
from tests.clihelp import env, error_lines, hil

PARAMS = get_target("etb").ecu.params
RUN = ("run", "etb", "--profile", "sine", "--duration", "0.6", "--transport", "virtual",
       "--no-plot", "--json")


def _metrics(tmp_path: Path, name: str, *args: str) -> dict:
    r = hil(*RUN, "--out", str(tmp_path / name), *args, env=env(tmp_path))
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _same_run(a: dict, b: dict) -> bool:
    keys = ("rms_error_pct", "max_abs_error_pct", "max_stick_ms", "final_state", "frames_logged")
    return all(a[k] == b[k] for k in keys)


def test_the_default_file_round_trips_exactly(tmp_path: Path) -> None:
    f = tmp_path / "default.toml"
    f.write_text(to_toml(PARAMS, "etb"))
    values = read_calibration(f, PARAMS)
    assert set(values) == set(PARAMS.names)
    assert PARAMS.resolve(values) == PARAMS.defaults()


def test_a_changed_value_round_trips_exactly(tmp_path: Path) -> None:
    vals = PARAMS.defaults()
    vals["pos_bandwidth_hz"] = 7.123456789012345
    vals["friction_mode"] = PARAMS["friction_mode"].choices.index("coulomb")
    f = tmp_path / "c.toml"
    f.write_text(to_toml(PARAMS, "etb", vals))
    assert PARAMS.resolve(read_calibration(f, PARAMS)) == vals


def test_hil_params_toml_runs_as_the_default_and_a_file_value_reaches_the_ecu(
        tmp_path: Path) -> None:
    r = hil("params", "etb", "--toml")
    assert r.returncode == 0, r.stderr
    full = tmp_path / "full.toml"
    full.write_text(r.stdout)
    default = _metrics(tmp_path, "default")
    assert _same_run(_metrics(tmp_path, "full", "--cal", str(full)), default)
    off = tmp_path / "off.toml"
    off.write_text('friction_mode = "off"  # no friction compensation\n')
    by_file = _metrics(tmp_path, "file", "--cal", str(off))
    assert _same_run(by_file, _metrics(tmp_path, "set", "--set", "friction_mode=off"))
    assert not _same_run(by_file, default)
    cfg = json.loads((tmp_path / "file" / "run_config.json").read_text())
    assert cfg["cal"] == {"friction_mode": "off"} and cfg["cal_file"] == str(off)
    # precedence: --set over the file; a target option given on the command line over the file
    assert _same_run(_metrics(tmp_path, "s", "--cal", str(off), "--set",
                              "friction_mode=stribeck"), default)
    assert _same_run(_metrics(tmp_path, "o", "--cal", str(off), "--compensation", "stribeck"),
                     default)


BAD = [
    ("pos_bandwith_hz = 10.0", "pos_bandwith_hz is not a known parameter; did you mean "
                               "pos_bandwidth_hz"),
    ('pos_bandwidth_hz = "10"', "pos_bandwidth_hz takes a number, got '10'"),
    ("pos_bandwidth_hz = true", "pos_bandwidth_hz takes a number, got True"),
    ("pos_bandwidth_hz = 400.0", "pos_bandwidth_hz=400 out of range [0.5, 40] Hz"),
    ("pos_bandwidth_hz = nan", "pos_bandwidth_hz: nan is not a finite number"),
    ("pos_i_enable = 1", "pos_i_enable takes true or false, got 1"),
    ("friction_mode = 2", "friction_mode takes a label in quotes, got 2"),
    ('friction_mode = "stribek"', "friction_mode is one of"),
    ("[position]\npos_kp = 1", "position is not a known parameter"),
    ("pos_bandwidth_hz = [1.0]", "pos_bandwidth_hz takes a number, got [1.0]"),
    ("pos_bandwidth_hz = ", "not a TOML file"),
    ("pos_bandwidth_hz = 1\npos_bandwidth_hz = 2", "not a TOML file"),
]


@pytest.mark.parametrize(("text", "why"), BAD)
def test_a_bad_file_is_refused_naming_the_file_and_the_key(tmp_path: Path, text: str,
                                                           why: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text + "\n")
    with pytest.raises(CalibrationError) as exc:
        read_calibration(f, PARAMS)
    msg = str(exc.value)
    assert msg.startswith(f"{f}: ") and why in msg and "\n" not in msg, msg


def test_a_missing_or_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no such calibration file"):
        read_calibration(tmp_path / "nope.toml", PARAMS)
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CalibrationError, match="cannot read it"):
        read_calibration(tmp_path / "bin.toml", PARAMS)


@pytest.mark.parametrize("text", ["pos_bandwidth_hz = 400.0", "bogus = 1"])
def test_hil_run_refuses_a_bad_file_in_one_line_before_any_process(tmp_path: Path,
                                                                   text: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text + "\n")
    r = hil(*RUN, "--out", str(tmp_path / "o"), "--cal", str(f), env=env(tmp_path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"error: --cal {f}: "), r.stderr
    assert not (tmp_path / "o").exists()
