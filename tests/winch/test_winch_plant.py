"""Behaviour of the winch plant (plant_emulator/winch): the valve's dead band, gains, lags and
hysteresis as the seed paper (seeds/proportional-valve-winch-heave-mpc.txt, sections II and V)
reports them, its efficiency figure, determinism, and the bench's frames and faults.

No test measures wall-clock speed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from canlayer.dbc import BusSpec, dbc_path
from canlayer.params import CalibrationError
from canlayer.tester import BusTester
from plant_emulator.faults import Fault, parse_fault
from plant_emulator.node import PlantNode
from plant_emulator.winch import PLANT
from plant_emulator.winch.bench import FAULT_KINDS, TRACE_COLUMNS, WinchBench
from plant_emulator.winch.model import (
    SWEEP_SPEEDS_M_S,
    W_PER_BAR_LPM,
    WinchPlant,
    corrected_to_valve_v,
    efficiency,
    efficiency_sweep,
    flow_speed_rps,
    generator_efficiency,
    hysteresis_width_v,
    operating_point,
    steady_state,
    triangle_ramp,
)
from plant_emulator.winch.params import (
    DEFAULT_WINCH,
    PAPER_LOADS_N,
    PLANT_PARAMS,
    WinchParams,
    winch_params,
)

P = DEFAULT_WINCH
R = P.play_half_width_v
LO, HI = P.deadband_lo_v, P.deadband_hi_v
NO_PLAY = winch_params(PLANT_PARAMS.resolve({"play_half_width_v": 0.0}))
Q12 = 4096


def up_branch_v(u_v: float, p: WinchParams = P) -> float:
    """Valve voltage that puts the spool at corrected voltage ``u`` when approached from
    neutral: the play leaves the spool r behind the voltage."""
    r = p.play_half_width_v
    return corrected_to_valve_v(u_v, p) + (r if u_v > 0 else -r)


# ------------------------------------------------------------------------------ dead band
def test_flow_map_dead_band_edges_are_where_declared() -> None:
    for s in np.linspace(LO, HI, 101):
        assert flow_speed_rps(float(s)) == 0.0
    assert flow_speed_rps(HI + 1e-3) == pytest.approx(P.gain_rps_per_v * 1e-3)
    assert flow_speed_rps(LO - 1e-3) == pytest.approx(-P.gain_rps_per_v * 1e-3)


@pytest.mark.parametrize(("params", "offset"), [(NO_PLAY, 0.0), (P, R)])
def test_dead_band_gives_no_flow_through_the_whole_chain(params: WinchParams,
                                                         offset: float) -> None:
    """From neutral, the motor stays at rest up to the declared edge (plus the play's r, the
    spool lagging the voltage) and turns just beyond it, each way."""
    lo, hi = params.deadband_lo_v, params.deadband_hi_v
    for v in (hi + offset - 0.01, lo - offset + 0.01, params.neutral_v):
        s = steady_state(v, 0.0, params)
        assert s["speed_rps"] == 0.0 and s["flow_lpm"] == 0.0
    assert steady_state(hi + offset + 0.05, 0.0, params)["speed_rps"] > 0.08
    assert steady_state(lo - offset - 0.05, 0.0, params)["speed_rps"] < -0.08


# ------------------------------------------------------------------------------ gains
def test_corrected_voltage_gain_is_linear_to_the_knee() -> None:
    speed = {u: steady_state(up_branch_v(u), 0.0)["speed_rps"] for u in (0.5, 1.0, 1.5)}
    assert speed[1.0] == pytest.approx(1.8, rel=0.02)
    assert (speed[1.5] - speed[0.5]) / 1.0 == pytest.approx(1.8, rel=0.02)
    neg = steady_state(up_branch_v(-1.0), 0.0)["speed_rps"]
    assert neg == pytest.approx(-1.8, rel=0.02)


def test_minus_two_volts_gives_the_papers_nonlinear_speed() -> None:
    """Paper: a -2 V corrected demand gave -4.8 rps (the linear model said -3.6)."""
    assert steady_state(up_branch_v(-2.0), 0.0)["speed_rps"] == pytest.approx(-4.8, rel=0.02)
    assert steady_state(up_branch_v(2.0), 0.0)["speed_rps"] == pytest.approx(4.8, rel=0.02)


def test_speed_step_time_constant_is_one_24th_second() -> None:
    """A corrected-voltage step beyond the dead band (0.2 V -> 1.2 V) reaches 63 % of its
    speed change after 1/24 s (the paper's 24 rad/s corner), within 10 %."""
    plant = WinchPlant()
    for _ in range(2000):
        plant.step_tick(up_branch_v(0.2))
    w0 = plant.speed_rps
    w = []
    for _ in range(1000):
        plant.step_tick(up_branch_v(1.2))
        w.append(plant.speed_rps)
    x = (np.array(w) - w0) / (w[-1] - w0)
    i = int(np.argmax(x >= 1.0 - math.exp(-1.0)))
    t63_s = (i + 1 - (x[i] - (1.0 - math.exp(-1.0))) / (x[i] - x[i - 1])) * 1e-3
    assert w[-1] - w0 == pytest.approx(1.8, rel=0.02)
    assert t63_s == pytest.approx(1.0 / 24.0, rel=0.10)


# ------------------------------------------------------------------------------ hysteresis
@pytest.fixture(scope="module")
def ramps() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The +-2.5 V corrected triangle over 40 s, without and with the paper's 0.3 V dither
    (100 Hz, held per 1 ms tick)."""
    return {"plain": triangle_ramp(), "dither": triangle_ramp(dither_v=0.3, dither_hz=100.0)}


def test_play_gives_a_hysteresis_of_two_r_without_dither(ramps) -> None:
    widths = hysteresis_width_v(*ramps["plain"])
    for w in widths:  # 2 r plus what the lags add at 0.25 V/s (about 0.02 V)
        assert 2 * R <= w <= 2 * R * 1.10


def test_dither_shrinks_the_hysteresis_and_raises_the_top_speed(ramps) -> None:
    plain = np.mean(hysteresis_width_v(*ramps["plain"]))
    dither = np.mean(hysteresis_width_v(*ramps["dither"]))
    assert dither <= 0.5 * plain
    w0, w1 = ramps["plain"][1], ramps["dither"][1]
    for ratio in (w1.max() / w0.max(), w1.min() / w0.min()):  # paper: about +10 %
        assert 1.05 <= ratio <= 1.20


def test_zero_dither_is_no_dither() -> None:
    a = triangle_ramp(period_s=2.0)
    b = triangle_ramp(period_s=2.0, dither_v=0.0, dither_hz=250.0)
    assert np.array_equal(a[1], b[1])


# ------------------------------------------------------------------------------ determinism
def _run(seed: int) -> dict[str, np.ndarray]:
    p = dataclasses.replace(P, static_load_n=4448.0)
    plant = WinchPlant(p, seed=seed)
    rows = []
    for k in range(3000):
        v = 5.745 + 3.0 * math.sin(2 * math.pi * 0.7 * k * 1e-3) \
            + 0.3 * math.sin(2 * math.pi * 0.1 * k)
        plant.step_tick(v)
        rows.append((plant.angle_rev, plant.speed_rps, plant.spool_v, plant.encoder_count(),
                     plant.hydraulics().power_in_w, plant.sample_tension_n()))
    a = np.array(rows)
    return {"state": a[:, :5], "tension_meas": a[:, 5]}


def test_model_is_deterministic_and_seeds_only_change_the_load_pin() -> None:
    a, b, c = _run(1), _run(1), _run(2)
    for key in a:
        assert np.array_equal(a[key], b[key])
    assert np.array_equal(a["state"], c["state"])
    assert not np.array_equal(a["tension_meas"], c["tension_meas"])
    noise = a["tension_meas"] - 4448.0
    assert 0.5 * P.load_noise_n < noise.std() < 2.0 * P.load_noise_n


# ------------------------------------------------------------------------------ efficiency
def test_efficiency_definition_in_both_quadrants() -> None:
    assert efficiency(600.0, 1000.0) == pytest.approx(0.6)  # reel in: P_out / P_in
    assert efficiency(-900.0, 100.0) == pytest.approx(0.9)  # reel out: |P| / (|P| + P_in)
    assert efficiency(0.0, 0.0) == 0.0
    assert efficiency(0.0, 50.0) == 0.0
    assert efficiency(-900.0, 100.0, losses_w=300.0) == pytest.approx(0.75)


@pytest.mark.parametrize(("v_m_s", "load_n"), [(2.0, 8896.0), (-1.0, 1112.0), (0.5, 4448.0)])
def test_static_operating_point_is_the_simulated_steady_state(v_m_s: float,
                                                              load_n: float) -> None:
    op = operating_point(v_m_s, load_n)
    sim = steady_state(op["valve_v"], load_n)
    assert sim["line_speed_m_s"] == pytest.approx(v_m_s, rel=1e-6)
    for key in ("p_pump_bar", "p_load_bar", "power_in_w", "power_out_w", "efficiency"):
        assert sim[key] == pytest.approx(op[key], rel=1e-6)


@pytest.fixture(scope="module")
def sweep() -> np.ndarray:
    return efficiency_sweep()


def _at(sweep: np.ndarray, load_n: float, v_m_s: float) -> float:
    i = PAPER_LOADS_N.index(load_n)
    j = int(np.argmin(np.abs(np.array(SWEEP_SPEEDS_M_S) - v_m_s)))
    return float(sweep[i, j])


def test_efficiency_sweep_has_the_papers_shape(sweep: np.ndarray) -> None:
    """Paper Fig. 8 (loads 1112..8896 N, +-3 m/s). The overall mean comes out above the
    paper's ~60 % (see plant_emulator/winch/model.py: with this reel-out definition the
    overrunning quadrant costs the pump little at every load)."""
    speeds = np.array(SWEEP_SPEEDS_M_S)
    out, inn = speeds < 0, speeds > 0
    heavy, light = PAPER_LOADS_N[-1], PAPER_LOADS_N[0]
    assert sweep[-1, out].max() > 0.85  # reel out, heaviest load assisting [90 %]
    assert sweep[0, out].max() == pytest.approx(0.80, abs=0.03)  # lightest [80 %]
    assert _at(sweep, heavy, 0.25) < _at(sweep, light, 0.25)  # reel in, low speed
    assert _at(sweep, heavy, 0.25) == pytest.approx(0.26, abs=0.03)  # [26 %]
    assert _at(sweep, light, 0.25) == pytest.approx(0.44, abs=0.03)  # [44 %]
    assert _at(sweep, light, 3.0) == pytest.approx(0.68, abs=0.03)  # [68 %]
    for row in sweep[:, inn]:  # reeling in, efficiency climbs with speed
        assert np.all(np.diff(row) > 0)
    assert 0.5 <= sweep.mean() <= 0.8  # [about 60 %]


def test_the_generator_reading_of_reel_out_efficiency(sweep: np.ndarray) -> None:
    """README's second table: the drive as a generator reeling out (the motor's friction and
    leakage the losses), reel-in as ours; its heavy-load peak falls below the light one's."""
    gen = efficiency_sweep(key="generator_efficiency")
    speeds = np.array(SWEEP_SPEEDS_M_S)
    out, inn = speeds < 0, speeds > 0
    assert np.array_equal(gen[:, inn], sweep[:, inn])
    peaks = gen[:, out].max(axis=1)
    assert [round(x * 100) for x in peaks] == [83, 88, 87, 79]  # 1112 .. 8896 N
    assert round(gen.mean() * 100) == 68
    assert gen[-1, out][0] == 0.0  # 0.25 m/s under 8896 N: the leakage alone runs faster
    w = -1.0 / P.line_per_rev_m  # by hand at 1 m/s under 4448 N
    dp = 4448.0 * P.bar_per_n - P.friction_bar
    q = P.motor_displacement_l * 60.0 / P.line_per_rev_m - P.motor_leak_lpm_per_bar * dp
    assert generator_efficiency(P, 4448.0, w) == pytest.approx(
        dp * q * W_PER_BAR_LPM / 4448.0, rel=1e-12)


def test_heavy_load_cannot_be_lifted_past_the_relief() -> None:
    """Reeling in against more than relief - back - margin of motor pressure: no lift, the
    load leaks out through the motor."""
    p = winch_params(PLANT_PARAMS.resolve({"relief_bar": 100.0}))
    s = steady_state(up_branch_v(1.0, p), 8896.0, p)
    assert s["speed_rps"] < 0.0 and s["flow_lpm"] == 0.0


# ------------------------------------------------------------------------------ bench
@pytest.fixture()
def spec() -> BusSpec:
    return BusSpec([dbc_path("winch.dbc"), dbc_path("bench.dbc")])


class Rig:
    """A WinchBench in a lockstep PlantNode, the ECU played by a BusTester."""

    def __init__(self, spec: BusSpec, heave_m: np.ndarray, faults: list[Fault] = (),
                 plant: dict | None = None, seed: int = 0) -> None:
        bench = PLANT.build_bench(spec, heave_m, seed, plant)
        self.node = PlantNode(PLANT, spec, bench, heave_m, list(faults), lockstep=True)
        self.ecu = BusTester(spec)
        self.k = 0
        self.frames: list = []

    @property
    def bench(self) -> WinchBench:
        return self.node.bench  # type: ignore[return-value]

    def tick(self, valve_v: float | None = None, **ecu: dict[str, int]) -> None:
        self.frames = self.node.tx_frames(self.k)
        for message, signals in ecu.items():
            self.node.on_frame(self.ecu.frame(message, **signals), self.k)
        if valve_v is not None:
            msg = self.ecu.frame("WINCH_VALVE", ValveVoltage=round(valve_v * Q12))
            assert self.node.on_frame(msg, self.k)
        self.node.integrate(self.k)
        self.k += 1

    def trace(self) -> dict[str, np.ndarray]:
        return self.node.truncated_trace()


def _raw_range(spec: BusSpec, message: str, signal: str) -> tuple[int, int]:
    sig = next(s for s in spec[message].message.signals if s.name == signal)
    return round(sig.minimum / sig.scale), round(sig.maximum / sig.scale)


def test_bench_trace_columns_are_the_specs() -> None:
    assert TRACE_COLUMNS[0] == "heave_m" and TRACE_COLUMNS[-1] == "pred_rx"
    assert len(TRACE_COLUMNS) == 22 and WinchBench.trace_columns is TRACE_COLUMNS


def test_the_trace_holds_the_ecus_valid_predictions_and_marks_their_ticks(spec: BusSpec) -> None:
    rig = Rig(spec, np.zeros(6))
    q11 = 2048
    rig.tick(valve_v=5.7)
    rig.tick(valve_v=5.7, WINCH_PREDICT={"PredictHeaveMid": q11 // 2, "PredictHeaveEnd": q11,
                                         "PredictValid": 1})
    rig.tick(valve_v=5.7)
    rig.tick(valve_v=5.7, WINCH_PREDICT={"PredictHeaveMid": 7, "PredictHeaveEnd": 9,
                                         "PredictValid": 0})  # not valid: not taken
    tr = rig.trace()
    assert list(tr["pred_rx"][:4]) == [0.0, 1.0, 0.0, 0.0]
    assert list(tr["pred_mid_m"][:4]) == [0.0, 0.5, 0.5, 0.5]
    assert list(tr["pred_end_m"][:4]) == [0.0, 1.0, 1.0, 1.0]


def test_bench_frames_carry_raw_values_in_range(spec: BusSpec) -> None:
    heave = np.concatenate([np.linspace(-1.0, 1.0, 300), np.full(50, 20.0),
                            np.full(50, -20.0)])
    rig = Rig(spec, heave, plant={"static_load_n": 4448.0})
    seen: dict[str, list[dict[str, int]]] = {"WINCH_HEAVE": [], "WINCH_ENCODER": [],
                                             "WINCH_AUX": []}
    for k in range(len(heave)):
        rig.tick(valve_v=9.0 if k < 200 else 2.0,
                 WINCH_STATUS={"EcuState": 1, "PositionRev": 512, "SetpointRev": -1024},
                 WINCH_CONTROL={"PidVoltage": 4096, "CorrectedVoltage": -8192})
        for name in seen:
            found = rig.ecu.find(rig.frames, name)
            if found is not None:
                seen[name].append(found)
    assert len(seen["WINCH_ENCODER"]) == len(heave) and len(seen["WINCH_AUX"]) == 40
    for name, rows in seen.items():
        for sig in rows[0]:
            lo, hi = _raw_range(spec, name, sig)
            assert all(lo <= r[sig] <= hi for r in rows), (name, sig)
    heave_raw = [r["HeavePosition"] for r in seen["WINCH_HEAVE"]]
    assert heave_raw[0] == -2048 and heave_raw[-6] == 32767 and heave_raw[-1] == -32768
    tr = rig.trace()
    assert np.array_equal(tr["enc_count"], [r["EncoderCount"] for r in seen["WINCH_ENCODER"]])
    assert np.array_equal(tr["enc_count"], np.floor(tr["pos_rev"] * P.encoder_cpr))
    tension = np.array([r["LineTension"] for r in seen["WINCH_AUX"]])
    assert np.all(np.abs(tension - 4448) <= 10)
    pressure = np.array([r["PumpPressure"] for r in seen["WINCH_AUX"]]) / 64.0
    assert np.allclose(pressure, tr["p_pump_bar"][::10], atol=1 / 128)
    assert tr["pos_rev"][-1] < tr["pos_rev"][199] and tr["pos_rev"][199] > 0.0
    assert np.allclose(tr["sp_rev"], heave / (math.pi * 0.446))
    assert tr["ecu_pos_rev"][-1] == 0.5 and tr["ecu_sp_rev"][-1] == -1.0
    assert tr["pid_v"][-1] == 1.0 and tr["corr_v"][-1] == -2.0


def test_valve_is_neutral_before_a_command_and_after_a_timeout(spec: BusSpec) -> None:
    rig = Rig(spec, np.zeros(200))
    for _ in range(20):
        rig.tick()
    for _ in range(50):
        rig.tick(valve_v=8.5)
    for _ in range(30):  # the ECU falls silent: 10 missed 1 ms cycles are a timeout
        rig.tick()
    valve = rig.trace()["valve_v"]
    assert np.all(valve[:20] == P.neutral_v) and P.neutral_v == pytest.approx(5.745)
    assert np.all(valve[20:70] == 8.5)
    assert np.all(valve[70:79] == 8.5)  # held until 10 cycles went by without a frame
    assert np.all(valve[79:] == P.neutral_v)  # then neutral for good, without a new frame
    assert rig.trace()["speed_rps"][20] == 0.0 and rig.trace()["speed_rps"][70] > 0.5


def _faulted(spec: BusSpec, specs: list[str], ticks: int = 600,
             valve=lambda k: 8.5) -> dict[str, np.ndarray]:
    faults = [parse_fault(s, FAULT_KINDS) for s in specs]
    rig = Rig(spec, np.zeros(ticks), faults, plant={"static_load_n": 2224.0})
    for k in range(ticks):
        rig.tick(valve_v=valve(k))
    return rig.trace()


def test_fault_values_parse_as_plain_numbers() -> None:
    assert parse_fault("encoder-jump:-4096@1.5", FAULT_KINDS).value == -4096.0
    assert parse_fault("load-step:-1112.5@0", FAULT_KINDS).value == -1112.5
    assert parse_fault("spool-stuck:250@2", FAULT_KINDS).count == 250


def test_encoder_jump_adds_an_offset_from_t_on(spec: BusSpec) -> None:
    base = _faulted(spec, [])
    jump = _faulted(spec, ["encoder-jump:-1000@0.2", "encoder-jump:33@0.4"])
    diff = jump["enc_count"] - base["enc_count"]
    assert np.all(diff[:200] == 0) and np.all(diff[200:400] == -1000)
    assert np.all(diff[400:] == -967)
    assert np.array_equal(jump["pos_rev"], base["pos_rev"])  # only the sensor jumps


def test_load_step_changes_the_tension_and_the_motor_pressure(spec: BusSpec) -> None:
    base = _faulted(spec, [])
    step = _faulted(spec, ["load-step:4448@0.2", "load-step:-10000@0.4"])
    assert np.all(step["tension_n"][:200] == 2224.0)
    assert np.all(step["tension_n"][200:400] == 6672.0)
    assert np.all(step["tension_n"][400:] == 0.0)  # a line cannot push
    dp = step["p_load_bar"][300] - base["p_load_bar"][300]
    assert dp == pytest.approx(4448.0 * P.bar_per_n, rel=1e-9)
    # the leakage costs the heavier load speed, and the pump's pressure follows the load
    assert step["speed_rps"][399] < base["speed_rps"][399]
    assert step["p_pump_bar"][399] > base["p_pump_bar"][399] + 70.0


def test_spool_stuck_holds_the_spool_for_ms(spec: BusSpec) -> None:
    trace = _faulted(spec, ["spool-stuck:100@0.3"], valve=lambda k: 8.5 if k < 320 else 2.0)
    spool, stuck = trace["spool_v"], trace["spool_stuck"]
    assert np.all(stuck[300:400] == 1.0) and stuck[299] == 0.0 and stuck[400] == 0.0
    assert np.all(spool[301:401] == spool[300])  # held while the valve reverses
    assert spool[420] < spool[300] - 1.0  # then it follows again
    assert trace["speed_rps"][399] > 0.0 and trace["speed_rps"][-1] < 0.0


# ------------------------------------------------------------------------------ parameters
def test_plant_parameters_resolve_from_a_toml_like_dict(spec: BusSpec) -> None:
    values = PLANT.resolve_plant({"static_load_n": "4448", "motor_displacement_l": 1.0,
                                  "encoder_cpr": 1024})
    p = winch_params(values)
    assert (p.static_load_n, p.motor_displacement_l, p.encoder_cpr) == (4448.0, 1.0, 1024)
    bench = PLANT.build_bench(spec, np.zeros(10), 0, {"encoder_cpr": 1024})
    assert bench.plant.params.encoder_cpr == 1024
    assert winch_params() == P
    assert {f.name for f in dataclasses.fields(WinchParams)} == set(PLANT_PARAMS.names)
    for prm in PLANT_PARAMS:  # every value says where it comes from
        assert any(tag in prm.doc for tag in ("[PAPER", "[REF3", "[ASSUMED")), prm.name


@pytest.mark.parametrize(("overrides", "key"), [
    ({"drum_diameter_m": 0.0}, "drum_diameter_m"),
    ({"deadband_lo_v": 8.0}, "deadband_lo_v"),
    ({"spool_tau_s": 0.04}, "speed_tau_s"),
    ({"encoder_cpr": 10.5}, "encoder_cpr"),
    ({"valve_gain": 2.0}, "valve_gain"),
])
def test_a_bad_plant_parameter_names_its_key(overrides: dict, key: str) -> None:
    with pytest.raises(CalibrationError, match=key):
        PLANT.resolve_plant(overrides)
