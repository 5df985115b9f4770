"""``hil identify``: the closed-loop identification experiments on the emulated throttle.

One ``hil identify all`` (a subprocess, as a user runs it: real ECU and plant processes on the
Unix transport, lockstep, width-checked) is shared by the module; the fits are also checked on
exact synthetic data, without the HIL.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware.etb.calibration import PARAMS
from hil.calfile import read_calibration
from hil.etb import identify as ident
from plant_emulator.etb.params import DEFAULT_ETB
from tests.clihelp import env, hil, node_processes
from tests.hilrun import run_scenario

# the done criterion of issue 8: these within 15 % of the plant's values
WITHIN_15 = ("ff_spring_k_a_pct", "ff_preload_a", "friction_fc_a", "friction_fs_a", "gth_b",
             "gth_a1", "gth_a0")


@pytest.fixture(scope="module")
def identified(tmp_path_factory) -> tuple[Path, dict, str]:
    d = tmp_path_factory.mktemp("identify")
    r = hil("identify", "all", "--transport", "unix", "--seed", "0", "--out", str(d / "out"),
            env=env(d), timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert node_processes(str(d)) == []
    return d / "out", json.loads((d / "out" / "identified.json").read_text()), r.stderr


def test_identify_all_recovers_the_plant_within_15_percent(identified) -> None:
    """Spring rate, preload, Fc, Fs, b, a1, a0 within 15 % of the plant's values; each beside
    the plant's true value in the calibration's units, with its error."""
    _, result, _ = identified
    truth = ident.true_values(DEFAULT_ETB)
    got = result["identified"]
    for key in WITHIN_15:
        e = got[key]
        assert e["true"] == pytest.approx(truth[key])
        assert e["error_pct"] == pytest.approx(100 * (e["value"] - e["true"]) / e["true"])
        assert abs(e["error_pct"]) < 15.0, (key, e)
    assert abs(got["ff_limp_home_pct"]["value"] - 8.0) < 0.3
    # vs: honestly not resolvable here; the data's upper bound holds the true value
    vs = got["friction_vs_pct_s"]
    assert vs["resolvable"] is False and "NOT resolvable" in vs["how"]
    assert vs["true"] <= vs["upper_bound"]


def test_identify_all_writes_a_calibration_the_ecu_reads(identified) -> None:
    out, result, stderr = identified
    cal = read_calibration(out / "calibration.toml", PARAMS)  # only keys `hil params` lists
    assert set(cal) == {p.name for p in PARAMS}
    for key, value in result["calibration_keys"].items():
        assert cal[key] == pytest.approx(value) if isinstance(value, float) else cal[key] == value
    assert cal["friction_mode"] == "stribeck"
    for key in ("gth_b", "gth_a1", "gth_a0", "ff_spring_k_a_pct", "ff_preload_a",
                "friction_fc_a", "friction_fs_a"):
        assert cal[key] == pytest.approx(result["identified"][key]["value"])
    assert (out / "identify.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ident.EXPERIMENTS:  # each experiment's run, re-runnable by hand
        run = out / "runs" / name
        assert (run / "trace.npz").exists() and (run / "setpoint.csv").exists()
        read_calibration(run / "experiment.toml", PARAMS)
        assert f"identify {name}: " in stderr  # progress: what it does, what it found


def test_identified_calibration_tracks_like_the_true_one(identified, tmp_path) -> None:
    """`hil run etb --cal DIR/calibration.toml` on the sine: RMS error within 10 % of the
    default (true-parameter) calibration's."""
    out, _, _ = identified
    cal_file = out / "calibration.toml"
    cal = read_calibration(cal_file, PARAMS)
    kw = {"profile": "sine", "duration_s": 2.0, "seed": 3, "transport": "unix"}
    m_true, _ = run_scenario(tmp_path / "true", **kw)
    m_ident, _ = run_scenario(tmp_path / "ident", cal=cal, cal_file=str(cal_file), **kw)
    assert m_ident["final_state"] == "RUN" and m_ident["dtcs"] == []
    assert m_ident["rms_error_pct"] <= 1.10 * m_true["rms_error_pct"], (m_ident, m_true)


def test_identify_that_cannot_converge_fails_in_one_line(tmp_path) -> None:
    """The plate cannot move (current limit 0.5 A below the preload): one error line, exit
    status 1, no traceback, no process left."""
    r = hil("identify", "spring", "--transport", "unix", "--set", "i_limit_a=0.5", "--out",
            str(tmp_path / "out"), env=env(tmp_path))
    assert r.returncode == 1
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "identify spring: the plate moved over" in errors[0], r.stderr
    assert "Traceback" not in r.stderr
    assert node_processes(str(tmp_path)) == []


@pytest.mark.parametrize("args, says", [
    (("spring", "--set", "nope=1"), "nope"),
    (("all", "--fault", "plant-stop@9"), "identify spring: --fault"),  # spring: 5.3 s
    (("frf", "--cal", "/nonexistent.toml"), "no such calibration file"),
])
def test_identify_bad_input_is_refused_before_anything_runs(tmp_path, args, says) -> None:
    r = hil("identify", *args, "--out", str(tmp_path / "out"), env=env(tmp_path))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error:") and says in r.stderr
    assert not (tmp_path / "out" / "runs").exists()


# ------------------------------------------------------------------ without the HIL
def test_true_values_are_the_calibration_defaults() -> None:
    """The truth the JSON compares with is the plant in the calibration's units, as
    ``firmware/etb/calibration.py`` derives its defaults from ``plant_emulator/etb/params.py``."""
    truth = ident.true_values(DEFAULT_ETB)
    d = PARAMS.defaults()
    for key in ("ff_spring_k_a_pct", "ff_preload_a", "ff_limp_home_pct", "friction_fc_a",
                "friction_fs_a", "friction_vs_pct_s", "gth_b", "gth_a1", "gth_a0"):
        assert truth[key] == pytest.approx(d[key], rel=2e-3), key
    assert truth["viscous_a_pct_s"] == pytest.approx(d["gth_a1"] / d["gth_b"], rel=2e-3)


def test_frf_fit_recovers_an_exact_model() -> None:
    f = np.array(ident.FRF_LINES_HZ)
    s = 2j * np.pi * f
    b, a1, a0 = 5000.0, 4.0, 40.0
    est = {"f_hz": f, "g": b / (s * s + a1 * s + a0)}
    free = ident.fit_frf(est)
    assert (free["b"], free["a1"], free["a0"]) == pytest.approx((b, a1, a0), rel=1e-6)
    tied = ident.fit_frf(est, k_a_pct=a0 / b, r_a_pct_s=a1 / b)
    assert (tied["b"], tied["a1"], tied["a0"]) == pytest.approx((b, a1, a0), rel=1e-9)


def test_spring_fit_on_a_synthetic_hysteresis_loop() -> None:
    """Exact currents of the quasi-static model on the spring design's ramp: k, preload,
    limp-home and the half-width come back; the plate dwells at limp-home while the
    preload flips."""
    v = PARAMS.resolve({})
    d = ident.spring_design(v)
    k, pre, lh, fh = 0.004, 0.9, 9.0, 0.6
    sp = d.sp_pct
    vel = np.gradient(sp, ident.TICK)
    # the notch: the plate holds at lh for 40 ms at each crossing (the setpoint runs on)
    x_held = sp.copy()
    for j in np.flatnonzero(np.diff(np.sign(sp - lh)) != 0):
        x_held[j:j + 40] = lh
    i = k * (x_held - lh) + pre * np.sign(x_held - lh) + fh * np.sign(vel)
    counts = (x_held / 100.0 * (v["tps1_count_100"] - v["tps1_count_0"]) + v["tps1_count_0"])
    counts2 = (x_held / 100.0 * (v["tps2_count_100"] - v["tps2_count_0"])
               + v["tps2_count_0"])
    tr = {"tps1_raw": counts, "tps2_raw": counts2, "i_meas_a": i, "setpoint_pct": sp,
          "ecu_state": np.ones_like(sp), "t_ms": np.arange(len(sp), dtype=float)}
    fit = ident.fit_spring(tr, v, d)
    assert fit["limp_home_pct"] == pytest.approx(lh, abs=1e-9)
    assert (fit["k_a_pct"], fit["preload_a"], fit["half_width_a"]) == pytest.approx(
        (k, pre, fh), rel=1e-6)
    assert math.isfinite(fit["residual_rms_a"])


# ------------------------------------------------------------------ a second throttle body
SECOND_PLANT = {  # friction x1.4, spring rate x1.35, preload x1.3, inertia x1.35
    "plate_inertia": 0.003283, "spring_k": 0.11745, "spring_preload": 0.5148,
    "coulomb": 0.3976, "static": 0.51688,
}


def test_identify_all_on_a_second_plant(tmp_path) -> None:
    """`--plant FILE` passes through to every experiment's run and to the truth the JSON
    compares with. Friction, spring and inertia at least 30 % off the default plant (and so
    off the nominal model the temporary servo uses): the same values within 15 %, a1 included
    (a1 = b R with R from the spring ramps at two speeds: from the Stribeck segments it was
    23.5 % high on this heavier body, their speed changes leaving the servo ringing)."""
    from plant_emulator.etb.params import PLANT_PARAMS, etb_params

    plant = tmp_path / "plant.toml"
    plant.write_text("".join(f"{k} = {v!r}\n" for k, v in SECOND_PLANT.items()))
    r = hil("identify", "all", "--transport", "unix", "--plant", str(plant), "--out",
            str(tmp_path / "out"), env=env(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads((tmp_path / "out" / "identified.json").read_text())
    assert result["plant_file"] == str(plant)
    p2 = etb_params(PLANT_PARAMS.resolve(SECOND_PLANT))
    truth, default = ident.true_values(p2), ident.true_values(DEFAULT_ETB)
    for key in ("friction_fc_a", "friction_fs_a", "ff_spring_k_a_pct", "gth_b"):
        assert abs(truth[key] / default[key] - 1.0) >= 0.25  # b = Km/J: 1/1.35 - 1 = -26 %
    assert p2.inertia / DEFAULT_ETB.inertia == pytest.approx(1.35, rel=1e-3)
    got = result["identified"]
    for key in WITHIN_15:
        assert got[key]["true"] == pytest.approx(truth[key])
        assert abs(got[key]["error_pct"]) < 15.0, (key, got[key])
    assert node_processes(str(tmp_path)) == []
