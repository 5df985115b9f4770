"""The plant's parameters as a declared, TOML-loadable set (``hil plant-params``, ``hil run
--plant FILE``): the declaration is the record's, the default file round-trips bit for bit, a
file reaches the plant in every run mode and transport, and a changed plant changes the run."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hilrun import payloads, run_scenario

from canlayer.params import CalibrationError
from hil.calfile import read_calibration, to_toml
from hil.run import inprocess
from hil.targets import get_target
from plant_emulator.etb.params import (
    BUS_FORMAT_FIELDS,
    DEFAULT_ETB,
    PLANT_PARAMS,
    EtbParams,
    etb_params,
)
from tests.clihelp import env, hil

ETB = get_target("etb")
FRICTION_30 = {"coulomb": 1.3 * DEFAULT_ETB.coulomb, "static": 1.3 * DEFAULT_ETB.static}


def test_the_declaration_is_the_record() -> None:
    fields = {f.name for f in dataclasses.fields(EtbParams)}
    assert set(PLANT_PARAMS.names) == fields - set(BUS_FORMAT_FIELDS)
    assert ETB.plant.params is PLANT_PARAMS
    assert etb_params() == DEFAULT_ETB
    # the historical values, exactly (the golden trace depends on them)
    assert (DEFAULT_ETB.coulomb, DEFAULT_ETB.static) == (0.284, 1.3 * 0.284)
    assert DEFAULT_ETB.stribeck_vel == 0.7 / 100.0 * (math.pi / 2.0)
    assert DEFAULT_ETB.inertia == pytest.approx(3.38e-3, rel=1e-12)
    assert (DEFAULT_ETB.adc_max, DEFAULT_ETB.current_q_bits, DEFAULT_ETB.substeps) == (4095, 10,
                                                                                         10)
    for p in PLANT_PARAMS:  # every doc says where its value comes from or what it derives
        assert p.unit and p.doc.strip()
    sourced = [p.name for p in PLANT_PARAMS
               if any(tag in p.doc for tag in ("[DV-E5]", "[LOH13]", "[SEED]", "[ASSUMED"))]
    assert {"coulomb", "static", "plate_inertia", "rotor_inertia", "km", "v_bat",
            "stribeck_vel"} <= set(sourced)


@pytest.mark.parametrize(("overrides", "why"), [
    ({"plate_inertia": 0.0}, "plate_inertia=0 out of range"),
    ({"rotor_inertia": -1e-6}, "rotor_inertia=-1e-06 out of range"),
    ({"resistance": 0.0}, "resistance=0 out of range"),
    ({"stribeck_vel": 0.0}, "stribeck_vel=0 out of range"),
    ({"static": 0.1}, "static=0.1 must be at least coulomb=0.284"),
    ({"coulomb": 0.5}, "static=0.3692 must be at least coulomb=0.5"),
    ({"tps2_v_open": 4.5}, "tps2_v_closed=4.5 must differ from tps2_v_open=4.5"),
    ({"adc_vref": 4.0}, "tps1_v_open=4.5 must not exceed adc_vref=4"),
    ({"substeps": 0}, "substeps=0 out of range"),
])
def test_physically_impossible_plants_are_refused_in_one_line(overrides: dict,
                                                              why: str) -> None:
    with pytest.raises(CalibrationError) as exc:
        PLANT_PARAMS.resolve(overrides)
    assert why in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_the_default_plant_file_round_trips_exactly(tmp_path: Path) -> None:
    f = tmp_path / "plant.toml"
    f.write_text(to_toml(PLANT_PARAMS, "etb", what="plant"))
    assert f.read_text().startswith("# Plant parameters of the etb target")
    values = read_calibration(f, PLANT_PARAMS, what="plant")
    assert set(values) == set(PLANT_PARAMS.names)
    assert etb_params(PLANT_PARAMS.resolve(values)) == DEFAULT_ETB
    odd = {**PLANT_PARAMS.defaults(), "coulomb": 0.1 + 0.2, "substeps": 7}
    f.write_text(to_toml(PLANT_PARAMS, "etb", odd, what="plant"))
    assert PLANT_PARAMS.resolve(read_calibration(f, PLANT_PARAMS, what="plant")) == odd


def test_hil_plant_params_lists_the_plant() -> None:
    r = hil("plant-params", "etb")
    assert r.returncode == 0, r.stderr
    assert "friction:" in r.stdout and "coulomb" in r.stdout and "N m" in r.stdout
    r = hil("plant-params", "etb", "--json")
    listed = json.loads(r.stdout)
    assert [d["name"] for d in listed] == list(PLANT_PARAMS.names)
    assert next(d for d in listed if d["name"] == "static")["lo"] == 0.0


def _stamped(log: Path) -> list[tuple[str, str]]:
    return [(ln.split()[0], ln.split()[2]) for ln in log.read_text().splitlines()]


def test_the_default_plant_file_gives_the_bit_identical_run(tmp_path: Path) -> None:
    r = hil("plant-params", "etb", "--toml")
    assert r.returncode == 0, r.stderr
    full = tmp_path / "full.toml"
    full.write_text(r.stdout)
    run = ("run", "etb", "--profile", "staircase", "--duration", "0.8", "--seed", "7",
           "--transport", "virtual", "--no-plot", "--out")
    a = hil(*run, str(tmp_path / "a"), env=env(tmp_path))
    b = hil(*run, str(tmp_path / "b"), "--plant", str(full), env=env(tmp_path))
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert _stamped(tmp_path / "a" / "frames.log") == _stamped(tmp_path / "b" / "frames.log")
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert m["plant_file"] == str(full)
    assert m["plant_params"] == PLANT_PARAMS.defaults()
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["plant_file"] is None
    cfg = json.loads((tmp_path / "b" / "run_config.json").read_text())
    assert cfg["plant_file"] == str(full) and set(cfg["plant"]) == set(PLANT_PARAMS.names)


@pytest.mark.parametrize(("mode", "transport"), [("lockstep", "virtual"), ("lockstep", "unix"),
                                                 ("realtime", "unix")])
def test_more_friction_reaches_the_plant_and_changes_the_run(tmp_path: Path, mode: str,
                                                             transport: str) -> None:
    """The plant child gets the file's values through its RunConfig in every mode."""
    kw = dict(profile="sine", duration_s=1.5, seed=3, mode=mode, transport=transport)
    base, tr0 = run_scenario(tmp_path / "base", **kw)
    worn, tr1 = run_scenario(tmp_path / "worn", plant=FRICTION_30, plant_file="worn.toml", **kw)
    fc = FRICTION_30["coulomb"] / DEFAULT_ETB.km
    assert np.all(tr1["fc_true_a"] == fc) and np.all(tr0["fc_true_a"] < fc)
    assert np.all(tr1["fs_true_a"] == FRICTION_30["static"] / DEFAULT_ETB.km)
    assert worn["plant_params"]["coulomb"] == FRICTION_30["coulomb"]
    assert worn["plant_file"] == "worn.toml"
    if mode == "lockstep":
        assert payloads(tmp_path / "base" / "frames.log") != payloads(
            tmp_path / "worn" / "frames.log")
        assert worn["rms_error_pct"] != base["rms_error_pct"]
        # under-compensated: the plate sticks longer at the sine's reversals
        assert worn["max_stick_ms"] > base["max_stick_ms"]


def test_inprocess_build_takes_plant_overrides() -> None:
    _ecu, plant = inprocess.build(ETB, "step", 0.01, plant=FRICTION_30)
    assert plant.bench.plant.params.coulomb == FRICTION_30["coulomb"]
    _ecu, plant = inprocess.build(ETB, "step", 0.01)
    assert plant.bench.plant.params == DEFAULT_ETB
    with pytest.raises(CalibrationError, match="static=0.2 must be at least"):
        inprocess.build(ETB, "step", 0.01, plant={"static": 0.2})


def test_the_rise_time_bound_is_the_run_plants(tmp_path: Path) -> None:
    """A heavier plate (30 % more plate inertia) has a slower time-optimal step: the bound the
    rise time is judged against follows the plant file, not the default plant."""
    kw = dict(profile="step", duration_s=0.6, seed=0)
    m0, _ = run_scenario(tmp_path / "d", **kw)
    heavy = {"plate_inertia": 1.3 * DEFAULT_ETB.plate_inertia}
    m1, _ = run_scenario(tmp_path / "h", plant=heavy, plant_file="heavy.toml", **kw)
    assert m1["rise_time_bound_ms"] > 1.03 * m0["rise_time_bound_ms"]  # 55.6 against 52.8 ms
