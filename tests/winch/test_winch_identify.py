"""``hil identify winch`` (issue 11, item 1): the prediction model of the linearized winch is
measured through the real HIL (the ECU's test routine, the plant, the bus) and written into a
calibration the ECU takes."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from clihelp import hil

from hil.calfile import read_calibration
from hil.run.experiment import IdentifyConfig
from hil.targets import get_target
from hil.winch.identify import fit_first_order, lag_response, run_identify, step_means

WINCH = get_target("winch")
PLANT = WINCH.plant.resolve_plant()


def test_the_fit_recovers_an_exact_lag_from_step_means_of_a_quantized_encoder() -> None:
    """The estimator alone, on a noise-free first-order lag measured as the command measures
    the plant (step means over 10 ms from a 4096-count encoder): within 1 %."""
    t = np.arange(8000) * 1e-3
    ph = t % 1.0
    u = 1.2 * np.where(ph < 0.25, 4 * ph, np.where(ph < 0.75, 2 - 4 * ph, 4 * ph - 4))
    for k_true, tau_true in ((1.8, 1 / 24), (3.0, 0.12)):
        w = k_true * lag_response(u, tau_true)
        count = np.floor(np.concatenate([[0.0], np.cumsum(w)]) * 1e-3 * 4096)[:-1]
        idx = np.arange(2000, 8000 - 10, 10)
        w_meas = (count[idx + 10] - count[idx]) / 4096 / 0.01
        assert np.allclose(step_means(w, idx, 10), w_meas, atol=0.03)
        k, tau, _ = fit_first_order(u, w_meas, idx, 10)
        assert k == pytest.approx(k_true, rel=0.01) and tau == pytest.approx(tau_true, rel=0.01)


@pytest.fixture(scope="module")
def plain(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("identify")
    icfg = IdentifyConfig(target="winch", out=str(out), transport="virtual")
    return run_identify("winch", icfg, lambda line: None), out


def test_identified_model_and_calibration(plain: tuple[dict, Path]) -> None:
    """The gain is the valve's linear gain; the time constant is the chain's plus the lag the
    valve's residual play adds under dither (checked without the play below). The calibration
    file holds them and the ECU takes it."""
    r, out = plain
    k = r["identified"]["model_gain_rps_per_v"]
    tau = r["identified"]["model_tau_s"]
    assert k["true"] == PLANT["gain_rps_per_v"] and tau["true"] == PLANT["speed_tau_s"]
    assert k["value"] == pytest.approx(1.8, rel=0.06)
    assert tau["true"] < tau["value"] < 2 * tau["true"]
    assert r["fit_rms_rps"] < 0.1
    d = r["discrete_model"]
    assert d["a"] == pytest.approx(math.exp(-0.01 / tau["value"]))
    cal = read_calibration(out / "calibration.toml", WINCH.ecu.params)
    assert cal["model_gain_rps_per_v"] == pytest.approx(k["value"])
    assert cal["model_tau_s"] == pytest.approx(tau["value"])
    WINCH.ecu.build_calibration(cal)  # the ECU takes the file
    assert json.loads((out / "identified.json").read_text())["calibration_keys"] == {
        "model_gain_rps_per_v": k["value"], "model_tau_s": tau["value"]}
    assert (out / "runs" / "speed" / "trace.npz").is_file()


def test_without_the_valve_s_play_the_time_constant_is_the_chain_s(tmp_path: Path) -> None:
    """What a first-order model of the solenoid, spool and motor lags has as its time constant
    is their sum: without the play, the identified one is within 10 % of it."""
    plant = {"play_half_width_v": 0.0}
    icfg = IdentifyConfig(target="winch", out=str(tmp_path), transport="virtual",
                          run_fields={"plant": plant, "plant_file": "no-play"})
    r = run_identify("winch", icfg, lambda line: None)
    assert r["identified"]["model_tau_s"]["error_pct"] == pytest.approx(0, abs=10)
    assert r["identified"]["model_gain_rps_per_v"]["error_pct"] == pytest.approx(0, abs=4)


def test_hil_identify_winch_command(tmp_path: Path) -> None:
    out = tmp_path / "o"
    r = hil("identify", "winch", "--transport", "unix", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "model_tau_s" in r.stdout and f"hil run winch --cal {out}/calibration.toml" in r.stdout
    with (out / "calibration.toml").open("rb") as f:
        assert set(tomllib.load(f)) >= {"model_gain_rps_per_v", "model_tau_s"}
    bad = hil("identify", "winch", "--set", "model_tau_s=5", "--out", str(out))
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "model_tau_s" in bad.stderr
