"""``hil characterize winch``: the paper's valve observations come out of the emulated winch
through the real HIL (ECU test routine, plant, bus), and the measured calibration is right."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from hil.run.experiment import IdentifyConfig
from hil.winch.characterize import run_characterize
from plant_emulator.winch.params import DEFAULT_WINCH


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("characterize")
    icfg = IdentifyConfig(target="winch", out=str(out), transport="virtual")
    # 20 s triangles (the command's are 40 s): still quasi-static, 60 speed time constants a
    # quarter, and half the suite's time
    return run_characterize("all", icfg, lambda line: None, ramp_period_s=20.0), out


def test_dither_halves_the_hysteresis_and_lets_the_spool_travel_further(
        result: tuple[dict, Path]) -> None:
    h = result[0]["results"]["hysteresis"]
    assert h["dither_off"]["hysteresis_width_v"] > 0.25  # the play's 2r = 0.33 V shows
    assert h["width_reduction_pct"] >= 50.0
    assert 5.0 <= h["top_speed_gain_pct"] <= 15.0  # the paper: about +10 %


def test_measured_dead_band_and_gain_are_the_valves(result: tuple[dict, Path]) -> None:
    r = result[0]["results"]
    p = DEFAULT_WINCH
    assert r["deadband"]["deadband_lo_v"] == pytest.approx(p.deadband_lo_v, abs=0.03)
    assert r["deadband"]["deadband_hi_v"] == pytest.approx(p.deadband_hi_v, abs=0.03)
    g = r["gain"]
    assert g["gain_lin_rps_per_v"] == pytest.approx(1.8, rel=0.02)
    assert g["gain_knee_v"] == pytest.approx(1.68, abs=0.05)
    assert g["speed_at_minus_2v_rps"] == pytest.approx(-4.8, rel=0.03)  # the paper's point B'


def test_the_corrected_valve_tracks_a_linear_demand_within_5_pct(
        result: tuple[dict, Path]) -> None:
    assert result[0]["results"]["gain"]["linear_max_error_pct"] <= 5.0


def test_efficiency_has_the_papers_shape(result: tuple[dict, Path]) -> None:
    e = result[0]["results"]["efficiency"]["by_load"]
    heavy, light = e["8896"], e["1112"]
    assert heavy["reel_out_peak_pct"] > light["reel_out_peak_pct"] >= 75.0
    assert heavy["reel_in_low_speed_pct"] < light["reel_in_low_speed_pct"]
    for row in (heavy, light):
        assert row["reel_in_top_speed_pct"] > row["reel_in_low_speed_pct"] + 15.0
    gen = result[0]["results"]["efficiency"]["as_generator"]  # the other reading, beside it
    assert gen["reel_out_peak_pct"]["8896"] < gen["reel_out_peak_pct"]["1112"]
    assert gen["mean_pct"] < result[0]["results"]["efficiency"]["mean_pct"]


def test_outputs_and_the_calibration_file(result: tuple[dict, Path]) -> None:
    report, out = result
    for name in ("characterize.json", "hysteresis.png", "deadband.png", "gain.png",
                 "efficiency.png"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "characterize.json").read_text())["paper"]["deadband_lo_v"] == 4.37
    cal = tomllib.loads((out / "calibration.toml").read_text())
    flat = {k: v for group in cal.values() if isinstance(group, dict) for k, v in group.items()}
    flat.update({k: v for k, v in cal.items() if not isinstance(v, dict)})
    assert flat["deadband_lo_v"] == pytest.approx(report["measured_calibration"]["deadband_lo_v"])
    assert flat["gain_knee_v"] == pytest.approx(report["measured_calibration"]["gain_knee_v"])
