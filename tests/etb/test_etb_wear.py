"""Plant wear and change as faults: ``friction-scale:F@T``, ``preload-scale:F@T`` and
``friction-drift:F/S@T``. The trace's true-value columns (``fc_true_a``, ``fs_true_a``,
``preload_true_a``, in the ECU's current units) switch at the fault's tick with the right value,
the drift follows ``F**((t - T)/S)``, and the plate feels it."""

from __future__ import annotations

import numpy as np
import pytest

from hil.run import inprocess
from hil.run.results import ecu_states
from hil.targets import get_target
from plant_emulator.etb.model import EtbPlant, holding_current
from plant_emulator.etb.params import DEFAULT_ETB as P
from plant_emulator.faults import FACTOR_MAX, FaultError, parse_fault
from plant_emulator.trace import ArrayTrace

ETB = get_target("etb")
FC, FS, PRE = P.coulomb / P.km, P.static / P.km, P.spring_preload / P.km


def _trace(specs: list[str], profile: str = "staircase", duration_s: float = 1.0) -> dict:
    faults = [parse_fault(s, ETB.fault_kinds) for s in specs]
    ecu, plant = inprocess.build(ETB, profile, duration_s, seed=3, faults=faults)
    inprocess.run_loop(ecu, plant)
    return plant.truncated_trace()


def _all(column: np.ndarray, value: float) -> bool:
    """Every row is ``value`` (to rounding: the plant computes torque * scale / Km)."""
    return bool(np.allclose(column, value, rtol=1e-14, atol=0.0))


@pytest.fixture(scope="module")
def clean() -> dict:
    return _trace([])


def test_the_value_forms() -> None:
    k = ETB.fault_kinds
    f = parse_fault("friction-drift:1.5/20@2", k)
    assert (f.kind, f.value, f.period_s, f.at_tick) == ("friction-drift", 1.5, 20.0, 2000)
    assert parse_fault("friction-drift:1.5@2", k).period_s == 1.0  # F@T: S = 1
    assert parse_fault("friction-scale:0.5@0", k).value == 0.5
    for bad, why in [("friction-scale:0@1", "F > 0"), ("preload-scale:-1@1", "F > 0"),
                     ("friction-drift:2/0@1", "S > 0"), ("friction-drift:x/1@1", "'x'"),
                     ("friction-drift:2/-1@1", "S > 0"), ("friction-scale:2/1@1", "'2/1'")]:
        with pytest.raises(FaultError, match=why):
            parse_fault(bad, k)


def test_without_wear_the_true_values_are_the_nominal_ones(clean: dict) -> None:
    assert np.all(clean["fc_true_a"] == FC) and np.all(clean["fs_true_a"] == FS)
    assert np.all(clean["preload_true_a"] == PRE)


def test_friction_scale_switches_at_its_tick(clean: dict) -> None:
    tr = _trace(["friction-scale:2.5@0.4"])
    assert _all(tr["fc_true_a"][:400], FC) and _all(tr["fc_true_a"][400:], 2.5 * FC)
    assert _all(tr["fs_true_a"][:400], FS) and _all(tr["fs_true_a"][400:], 2.5 * FS)
    assert np.all(tr["preload_true_a"] == PRE)
    assert np.array_equal(tr["pos_pct"][:401], clean["pos_pct"][:401])  # row 400: state at T
    assert not np.array_equal(tr["pos_pct"], clean["pos_pct"])


def test_preload_scale_switches_at_its_tick(clean: dict) -> None:
    tr = _trace(["preload-scale:0.5@0.3"])
    assert _all(tr["preload_true_a"][:300], PRE)
    assert _all(tr["preload_true_a"][300:], 0.5 * PRE)
    assert np.all(tr["fc_true_a"] == FC)
    assert np.array_equal(tr["pos_pct"][:301], clean["pos_pct"][:301])
    assert not np.array_equal(tr["pos_pct"], clean["pos_pct"])


def test_friction_drift_follows_the_formula() -> None:
    tr = _trace(["friction-drift:2/0.5@0.2"])
    assert _all(tr["fc_true_a"][:201], FC)  # F**0 at T itself
    for k in (201, 333, 450, 700, 999):
        want = 2.0 ** ((k - 200) / 500.0)
        assert tr["fc_true_a"][k] == pytest.approx(FC * want, rel=1e-12), k
        assert tr["fs_true_a"][k] == pytest.approx(FS * want, rel=1e-12), k
    assert np.all(np.diff(tr["fc_true_a"][200:]) > 0)
    assert np.all(tr["preload_true_a"] == PRE)
    # F@T means a factor F per second, and a drift rides on a friction-scale
    tr = _trace(["friction-scale:1.5@0.1", "friction-drift:3@0.5"])
    assert tr["fc_true_a"][300] == pytest.approx(1.5 * FC, rel=1e-12)
    assert tr["fc_true_a"][900] == pytest.approx(1.5 * FC * 3.0 ** 0.4, rel=1e-12)


def test_a_runaway_drift_stops_at_the_cap() -> None:
    tr = _trace(["friction-drift:1000/0.01@0.1"], duration_s=0.3)
    assert np.all(np.isfinite(tr["fc_true_a"]))
    assert tr["fc_true_a"][-1] == pytest.approx(FACTOR_MAX * FC, rel=1e-12)
    assert np.all(np.isfinite(tr["pos_pct"]))


def test_three_times_the_friction_makes_the_plate_stick_longer_on_a_sine() -> None:
    def stick(specs: list[str]) -> float:
        tr = _trace(specs, profile="sine", duration_s=3.0)
        values = ETB.ecu.params.resolve({})
        m = ETB.metrics(ArrayTrace(tr), values, ecu_states(ETB, ETB.bus_spec()), None)
        return m["max_stick_ms"]

    clean, worn = stick([]), stick(["friction-scale:3@0.5"])
    assert worn > 3.0 * clean and worn > 20.0, (clean, worn)


def _stuck_for(plant: EtbPlant, i_net_a: float, ticks: int = 300) -> bool:
    """Whether the plate at 50 %, driven by the nominal holding current + ``i_net_a``, stays
    at rest for ``ticks`` ms."""
    i = holding_current(P, 50.0) + i_net_a
    plant.i_a = i
    for _ in range(ticks):
        plant.step_tick(i * P.resistance / P.v_bat, True)
        if not plant.stuck:
            return False
    return True


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_the_model_feels_the_scales(direction: float) -> None:
    """Directly on the physics: breakaway moves with the friction scale, and a weaker spring
    preload lets the nominal holding current open the plate."""
    assert not _stuck_for(EtbPlant(pos0_pct=50.0), direction * 1.5 * FS)
    worn = EtbPlant(pos0_pct=50.0)
    worn.friction_scale = 2.0
    assert _stuck_for(worn, direction * 1.95 * FS)
    worn = EtbPlant(pos0_pct=50.0)
    worn.friction_scale = 2.0
    assert not _stuck_for(worn, direction * 2.05 * FS)
    slack = EtbPlant(pos0_pct=50.0)
    slack.preload_scale = 0.01  # net torque = 0.99 T_pre > Ts: it opens
    assert _stuck_for(EtbPlant(pos0_pct=50.0), 0.0)
    assert not _stuck_for(slack, 0.0)
    assert slack.pos_pct > 50.0


def test_sliding_friction_is_scaled_too() -> None:
    """Once moving, the plate decelerates with the scaled Coulomb friction: a worn plate
    coasts a shorter way from the same speed (no drive, spring balanced at the start)."""
    def coast(scale: float) -> float:
        plant = EtbPlant(pos0_pct=50.0)
        plant.friction_scale = scale
        plant.vel_rad_s = 2.0
        plant.i_a = holding_current(P, 50.0)
        plant.step_tick(plant.i_a * P.resistance / P.v_bat, True)
        return plant.pos_pct

    assert coast(1.0) > coast(2.0) > 50.0
