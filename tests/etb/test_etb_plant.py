"""Behaviour of the ETB plant (plant_emulator.etb_model) and its step bound (bound.py).

Each test checks a behaviour the seed paper (seeds/throttle-by-wire-adaptive-friction.txt)
reports or the bench relies on. No test measures wall-clock speed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from canlayer.timebase import TICK_S
from plant_emulator.etb.model import EtbPlant, holding_current, tps_counts_to_pct
from plant_emulator.etb.params import DEFAULT_ETB, EtbParams
from plant_emulator.etb.time_optimal import simulate_single_switch, time_optimal_step

P = DEFAULT_ETB
TAU_E = P.inductance / P.resistance  # 1 ms


def duty_for_current(i_a: float, params: EtbParams = P) -> float:
    """Duty whose steady-state current at rest is ``i_a`` (V = R i, no back-EMF at rest)."""
    return i_a * params.resistance / params.v_bat


class CurrentPI:
    """Float PI current loop run once per tick, zero cancelling the R/L pole (about 100 Hz)."""

    def __init__(self, params: EtbParams = P, bandwidth_hz: float = 100.0) -> None:
        wc = 2.0 * math.pi * bandwidth_hz
        self.kp = wc * params.inductance / params.v_bat
        self.ki = wc * params.resistance / params.v_bat * TICK_S
        self.integ = 0.0

    def __call__(self, ref_a: float, i_a: float) -> float:
        err = ref_a - i_a
        self.integ += self.ki * err
        return self.kp * err + self.integ


# ------------------------------------------------------------------------------- stiction
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_stiction_holds_below_static_friction(direction: float) -> None:
    """Net motor torque 2 % below Ts (after the spring) leaves the plate stuck for 0.5 s."""
    plant = EtbPlant(pos0_pct=50.0)
    i_hold = holding_current(P, 50.0)
    plant.i_a = i_hold
    duty = duty_for_current(i_hold + direction * 0.98 * P.static / P.km)
    for _ in range(500):
        plant.step_tick(duty, True)
        assert plant.stuck
    assert plant.pos_pct == 50.0


@pytest.mark.parametrize("margin", [1.02, 1.2])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_breakaway_instant_matches_current_step(margin: float, direction: float) -> None:
    """Slightly above Ts it breaks away at the analytic instant of a first-order current step.

    While stuck w = 0, so i(t) = i_hold + dI (1 - exp(-t/tau)), tau = L/R; breakaway when
    Km (i - i_hold) = Ts, i.e. t_b = tau ln(dI / (dI - Ts/Km)) = tau ln(m / (m - 1)).
    """
    plant = EtbPlant(pos0_pct=50.0)
    i_hold = holding_current(P, 50.0)
    plant.i_a = i_hold
    duty = duty_for_current(i_hold + direction * margin * P.static / P.km)
    t_b = TAU_E * math.log(margin / (margin - 1.0))
    t_detect = None
    for _ in range(100):
        plant.step_tick(duty, True)
        if not plant.stuck:
            t_detect = plant.time_s
            break
    assert t_detect is not None, "never broke away"
    assert t_b <= t_detect <= t_b + TICK_S + 1e-12  # first tick that ends after t_b
    assert math.copysign(1.0, plant.vel_rad_s) == direction


# ------------------------------------------------------------------------------- drift
def _excite(plant: EtbPlant, i_mean: float, sigma_a: float, ticks: int, seed: int) -> None:
    """Zero-mean white current excitation N(0, sigma) per tick around ``i_mean`` (float PI)."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(ticks).tolist()
    pi = CurrentPI()
    pi.integ = duty_for_current(i_mean)
    for z in noise:
        plant.step_tick(pi(i_mean + sigma_a * z, plant.i_a), True)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("band_frac", [-0.9, -0.6, 0.6, 0.9])
def test_zero_mean_excitation_drifts_to_end_of_travel(seed: int, band_frac: float) -> None:
    """Seed section 2: open-loop zero-mean excitation drives the plate to an end, not to 50 %.

    A "holding current for mid-travel" is any current within the stiction band
    i_spring(50 %) +- Ts/Km (+-0.96 A); here one at band_frac of it, checked to hold the plate at
    rest first. The excitation dithers the friction away and the plate seeks where Km i balances
    the spring; the spring changes by only k * 90 deg = 0.14 N m (0.36 A) over the whole travel,
    far less than the band, so it runs to the open stop or back to limp-home. The closed side
    ends at limp-home (8 %), not at the 0 % stop: the preload notch holds any |Km i| < T_pre.
    """
    i_mean = holding_current(P, 50.0) + band_frac * P.static / P.km
    plant = EtbPlant(seed=seed, pos0_pct=50.0)
    plant.i_a = i_mean
    for _ in range(300):
        plant.step_tick(duty_for_current(i_mean), True)
    assert plant.stuck and plant.pos_pct == 50.0  # it does hold the plate at mid-travel
    _excite(plant, i_mean, sigma_a=1.5, ticks=4000, seed=100 + seed)
    _excite(plant, i_mean, sigma_a=0.0, ticks=300, seed=0)  # excitation off: let it settle
    if band_frac > 0.0:
        assert plant.pos_pct >= 98.0
    else:
        assert abs(plant.pos_pct - P.limp_home_pct) <= 0.5


def test_exact_spring_holding_current_does_not_drift() -> None:
    """Contrast: with the friction-free spring balance current the dithered plate stays put.

    This isolates the mechanism of the drift test: it is the friction band, not the excitation.
    """
    i_mean = holding_current(P, 50.0)
    for seed in (0, 1, 2):
        plant = EtbPlant(seed=seed, pos0_pct=50.0)
        plant.i_a = i_mean
        _excite(plant, i_mean, sigma_a=1.5, ticks=4000, seed=200 + seed)
        assert abs(plant.pos_pct - 50.0) < 15.0, plant.pos_pct


# ------------------------------------------------------------------------------- spring
def _position_ramp(plant: EtbPlant, lo: float, hi: float, seconds: float) -> tuple:
    """Closed-loop slow position ramp lo -> hi -> lo (the seed's quasi-static test).

    Float PID position loop -> current reference -> CurrentPI; returns the (pos %, current A)
    samples of the rising and the falling half.
    """
    pi = CurrentPI()
    kp, kd, ki = 30.0, 0.4, 300.0  # A/rad, A s/rad, A/(rad s)
    integ = 0.0
    n = int(seconds / TICK_S)
    halves: list[list[tuple[float, float]]] = [[], []]
    for half in (0, 1):
        for k in range(n):
            f = k / n if half == 0 else 1.0 - k / n
            target = lo + (hi - lo) * f
            e = (target - plant.pos_pct) / 100.0 * P.travel_rad
            integ += ki * e * TICK_S
            i_ref = kp * e - kd * plant.vel_rad_s + integ
            plant.step_tick(pi(i_ref, plant.i_a), True)
            halves[half].append((plant.pos_pct, plant.i_a))
    return halves[0], halves[1]


def _mean_current_at(samples: list[tuple[float, float]], grid: np.ndarray) -> np.ndarray:
    """Mean current in 2 %-wide position bins centred on ``grid``."""
    pos = np.array([s[0] for s in samples])
    cur = np.array([s[1] for s in samples])
    return np.array([cur[np.abs(pos - g) < 1.0].mean() for g in grid])


def test_quasi_static_ramp_shows_stiction_hysteresis() -> None:
    """Seed Fig. 3: up- and down-ramp currents differ by about 2 Tc/Km at the same position."""
    plant = EtbPlant(pos0_pct=P.limp_home_pct)
    up, down = _position_ramp(plant, 15.0, 95.0, seconds=3.0)
    grid = np.arange(25.0, 86.0, 5.0)
    gap = _mean_current_at(up, grid) - _mean_current_at(down, grid)
    expected = 2.0 * P.coulomb / P.km
    assert np.all(np.abs(gap - expected) < 0.2 * expected), gap
    # and the midline is the spring: (up + down)/2 ~ tau_spring/Km
    mid = 0.5 * (_mean_current_at(up, grid) + _mean_current_at(down, grid))
    spring = np.array([holding_current(P, g) for g in grid])
    assert np.all(np.abs(mid - spring) < 0.1)


# ------------------------------------------------------------------------------- stops
def test_hard_stops_are_never_passed() -> None:
    """Full duty each way pins the plate at exactly 100 % / 0 % and never beyond."""
    plant = EtbPlant()
    seen = []
    for duty in (1.0, -1.0, 1.0):
        for _ in range(300):
            plant.step_tick(duty, True)
            assert 0.0 <= plant.pos_pct <= 100.0
            seen.append(plant.pos_pct)
        assert plant.pos_pct == (100.0 if duty > 0 else 0.0)
        assert plant.vel_rad_s == 0.0


def test_disabled_bridge_returns_to_limp_home() -> None:
    """Open H-bridge at 50 %: the spring returns the plate to limp-home within 400 ms.

    Spring + preload minus Coulomb friction accelerate the plate (J = 3.38e-3 kg m^2) to
    limp-home in about 180 ms; it arrives at about 390 %/s, swings once through it (to about
    2.4 %) and the preload notch holds it from about 350 ms. (The 300 ms this test allowed
    before was set against the plate-only J = 2.1e-3, which settled by about 260 ms.)
    """
    plant = EtbPlant(pos0_pct=50.0)
    plant.i_a = holding_current(P, 50.0)  # was being held, then the bridge opens
    for k in range(1000):
        plant.step_tick(0.7, False)  # duty is ignored while disabled
        if k >= 399:
            assert abs(plant.pos_pct - P.limp_home_pct) <= 0.5, (k, plant.pos_pct)
    assert plant.stuck and plant.i_a == 0.0
    assert plant.pos_pct == pytest.approx(P.limp_home_pct, abs=1e-9)


def test_disabled_bridge_current_decays_through_diodes() -> None:
    """Open bridge: L di/dt = -(Vbat + 2 Vd) - R i - Kb w until i = 0; then i stays 0."""
    plant = EtbPlant(pos0_pct=50.0)
    plant.i_a = 5.0
    h = P.substep_s
    plant.step_substeps(0.0, False, 1)
    rate = (P.v_bat + 2 * P.v_diode + P.resistance * 5.0) / P.inductance
    assert 5.0 - plant.i_a == pytest.approx(rate * h, rel=0.05)
    for _ in range(9):
        plant.step_substeps(0.0, False, 1)
        assert plant.i_a >= 0.0  # never driven negative: no braking current
    assert plant.i_a == 0.0
    for _ in range(200):
        plant.step_tick(0.0, False)
        assert plant.i_a == 0.0


# ------------------------------------------------------------------------------- sensors
def _run_sensors(seed: int, ticks: int = 1000) -> list[tuple[int, int, int]]:
    plant = EtbPlant(seed=seed, pos0_pct=20.0)
    out = []
    for k in range(ticks):
        out.append(plant.sample_sensors())
        plant.step_tick(0.25 + 0.2 * math.sin(2 * math.pi * 3.0 * k * TICK_S), True)
    return out


def test_same_seed_same_run_different_seed_different_noise() -> None:
    a, b, c = _run_sensors(7), _run_sensors(7), _run_sensors(8)
    assert a == b
    assert a != c
    diff = sum(x != y for x, y in zip(a, c, strict=True))
    assert diff > 500  # noise differs nearly every tick, not just once


def test_sensor_lines_and_tps2_offset() -> None:
    quiet = dataclasses.replace(P, tps_noise_counts=0.0, current_noise_a=0.0)
    plant = EtbPlant(quiet, pos0_pct=0.0)
    assert plant.sample_sensors()[:2] == (410, 3686)  # 0.5 V -> 409.5, 4.5 V -> 3685.5 (half up)
    plant.pos_rad = quiet.travel_rad
    assert plant.sample_sensors()[:2] == (3686, 410)
    plant.pos_rad = 0.3 * quiet.travel_rad
    t1, t2, _ = plant.sample_sensors()
    plant.pos_rad = 0.6 * quiet.travel_rad
    u1, u2, _ = plant.sample_sensors()
    assert u1 > t1 and u2 < t2  # opposite slopes
    assert tps_counts_to_pct(u1, 1) == pytest.approx(60.0, abs=0.05)
    assert tps_counts_to_pct(u2, 2) == pytest.approx(60.0, abs=0.05)
    plant.tps2_offset_pct = 10.0
    v1, v2, _ = plant.sample_sensors()
    assert v1 == u1
    assert tps_counts_to_pct(v2, 2) == pytest.approx(70.0, abs=0.05)
    plant.i_a = 1.5
    assert plant.sample_sensors()[2] == 1536
    plant.i_a = -40.0
    assert plant.sample_sensors()[2] == -32768
    assert plant.vbat_q8_raw() == 3456


def test_sensor_noise_levels() -> None:
    plant = EtbPlant(seed=3, pos0_pct=50.0)
    plant.i_a = 1.0
    s = np.array([plant.sample_sensors() for _ in range(4000)], dtype=float)
    assert 0.85 < s[:, 0].std() < 1.15 and 0.85 < s[:, 1].std() < 1.15
    assert s[:, 0].mean() == pytest.approx(2047.5, abs=0.1)
    assert s[:, 2].std() / 1024 == pytest.approx(P.current_noise_a, rel=0.1)


# ------------------------------------------------------------------------------- bound
@pytest.fixture(scope="module")
def bound() -> dict:
    return time_optimal_step(P, 10.0, 80.0, 0.9)


def test_time_optimal_step_bound(bound: dict) -> None:
    """10 -> 80 % at 90 % duty: rise time 30..90 ms, comes to rest at 80 % (+-0.2 %)."""
    assert 30.0 < bound["rise_time_ms"] < 90.0
    assert bound["rest_pos_pct"] == pytest.approx(80.0, abs=0.2)
    run = bound["run"]
    assert max(run.pos_pct) <= 80.0 + 0.2  # no overshoot before the rest point
    assert bound["switch_time_ms"] < bound["arrival_time_ms"]
    assert not run.hit_stop


def test_switch_time_is_the_optimum_of_the_family(bound: dict) -> None:
    """Switching 0.5 ms earlier stops short, 0.5 ms later overshoots the target."""
    ts = bound["switch_time_ms"] * 1e-3
    early = simulate_single_switch(P, 10.0, 80.0, 0.9, ts - 0.5e-3)
    late = simulate_single_switch(P, 10.0, 80.0, 0.9, ts + 0.5e-3)
    assert early.rest_pos_pct < 80.0 - 0.2
    assert late.rest_pos_pct > 80.0 + 0.2


def test_bound_uses_the_plant_physics() -> None:
    """A heavier plate (same code path, other params) gives a slower bound."""
    heavy = dataclasses.replace(P, plate_inertia=2.0 * P.plate_inertia,
                                rotor_inertia=2.0 * P.rotor_inertia)
    assert heavy.inertia == pytest.approx(2.0 * P.inertia)
    assert time_optimal_step(heavy)["rise_time_ms"] > time_optimal_step(P)["rise_time_ms"]
