"""A second target, defined only in tests/dummy_target (an application, a plant, a two-frame DBC),
runs through ``hil run`` with no change to the platform: registered by ``HIL_TARGETS``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hilrun import payloads, run_scenario

from canlayer.params import CalibrationError
from hil.targets import get_target

REPO = Path(__file__).resolve().parents[2]
TESTS = REPO / "tests"
PLATFORM = ("canlayer", "firmware", "plant_emulator", "hil")


@pytest.fixture
def dummy_env(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    monkeypatch.setenv("HIL_TARGETS", "dummy_target")
    path = os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p)
    monkeypatch.setenv("PYTHONPATH", path)  # the unix transport's children import it too
    return dict(os.environ)


def test_no_platform_file_names_the_dummy_target() -> None:
    for package in PLATFORM:
        for p in (REPO / package).rglob("*.py"):
            assert "dummy" not in p.read_text().lower(), p


def test_hil_run_dummy_over_real_processes(tmp_path: Path, dummy_env: dict[str, str]) -> None:
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "dummy", "--duration", "1.5",
                        "--transport", "unix", "--channel", "dummy", "--out", str(out),
                        "--json"], capture_output=True, text=True, timeout=120, cwd=REPO,
                       env=dummy_env)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["target"] == "dummy" and m["final_state"] == "RUN" and m["dtcs"] == []
    assert m["final_pos_mm"] == pytest.approx(20.0, abs=0.05)  # P loop, 8 /s, 1.1 s after
    assert m["frames_rejected"] == 0 and m["frames_logged"] == 3 * 1500  # sensor, sync, cmd
    assert (out / "plot.png").stat().st_size > 1000
    d = subprocess.run([sys.executable, "-m", "cantools", "decode", str(out / "bus.dbc")],
                       input=(out / "frames.log").read_text()[:4000], capture_output=True,
                       text=True, timeout=60)
    assert "DUMMY_SENSOR(" in d.stdout and "DUMMY_COMMAND(" in d.stdout
    assert "BENCH_SYNC(" in d.stdout  # bus.dbc holds the bench's frames too


def test_dummy_lockstep_repeats_and_its_faults_work(tmp_path: Path,
                                                   dummy_env: dict[str, str]) -> None:
    kw = dict(target="dummy", profile="step", duration_s=0.8, seed=4)
    a, _ = run_scenario(tmp_path / "a", **kw)
    run_scenario(tmp_path / "b", **kw)
    assert payloads(tmp_path / "a" / "frames.log") == payloads(tmp_path / "b" / "frames.log")
    m, tr = run_scenario(tmp_path / "f", faults=["plant-stop@0.5"], **kw)
    assert m["final_state"] == "LIMP" and [d["dtc"] for d in m["dtcs"]] == ["SENSOR_TIMEOUT"]
    assert m["limp_entered_ms"] == 500 + 9  # last frame at 499, 10 periods
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "dummy", "--fault",
                        "tps2-offset:10@0.1", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60, cwd=REPO, env=dummy_env)
    assert r.returncode == 2 and "unknown fault 'tps2-offset'" in r.stderr  # an ETB fault


def test_a_plant_without_declared_parameters(tmp_path: Path, dummy_env: dict[str, str]) -> None:
    """The dummy plant declares no parameters: no --plant, no plant-params, metrics say None."""
    m, _ = run_scenario(tmp_path / "a", target="dummy", profile="step", duration_s=0.1)
    assert m["plant_params"] is None and m["plant_file"] is None
    for args in (("plant-params", "dummy"), ("run", "dummy", "--plant", "x.toml")):
        r = subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                           text=True, timeout=60, cwd=REPO, env=dummy_env)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    with pytest.raises(CalibrationError, match="declares no plant parameters"):
        get_target("dummy").plant.resolve_plant({"coulomb": 1.0})
