"""ETB application (firmware/etb/app.py) through ``make_ecu`` with hand-made frames, and the
control blocks it uses (firmware/common/blocks/control.py) one by one.

Sensor counts for a position p (%): TPS1 = round(409.5 + 32.76 p), TPS2 = round(3685.5 -
32.76 p) (0.5 V .. 4.5 V of a 12-bit ADC, rounded half up).
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware.common.blocks.control import (
    DS_IMPLAUSIBLE,
    DS_OK,
    DS_RANGE1,
    DS_RANGE2,
    FRICTION_COULOMB,
    FRICTION_OFF,
    FRICTION_STRIBECK,
    CurrentPiState,
    DualSensorState,
    PidState,
    ShaperState,
    current_pi_step,
    dual_sensor_step,
    duty_from_voltage,
    friction_comp,
    pid_step,
    shaper_reset,
    shaper_step,
)
from firmware.common.e2e import E2E_OK, E2ERxState, e2e_check
from firmware.ecu_node import EcuNode, make_ecu
from firmware.etb.app import (
    DTC_SENSOR_TIMEOUT,
    DTC_TPS1_RANGE,
    DTC_TPS2_RANGE,
    DTC_TPS_PLAUSIBILITY,
    STATE_INIT,
    STATE_LIMP,
    STATE_RUN,
)
from firmware.etb.calibration import build_calibration
from hil.frames import EtbFrames

CAL = build_calibration()
FRAMES = EtbFrames()


def tps_counts(p: float) -> tuple[int, int]:
    return math.floor(409.5 + 32.76 * p + 0.5), math.floor(3685.5 - 32.76 * p + 0.5)


class Bench:
    """A real ECU fed with E2E-protected frames built by the DBC codecs."""

    def __init__(self) -> None:
        self.f = FRAMES
        self.node: EcuNode = make_ecu(self.f)
        self.ctr = {"s": 0, "d": 0, "a": 0}

    @property
    def app(self):  # type: ignore[no-untyped-def]
        return self.node.app

    def push(self, codec, values: tuple[int, ...], key: str, *, counter: int | None = None,
             bad_crc: bool = False) -> None:  # type: ignore[no-untyped-def]
        if counter is None:
            counter = self.ctr[key]
            self.ctr[key] = (counter + 1) & 0x0F
        data = codec.encode_protected(values, counter)
        if bad_crc:
            data[0] ^= 0x5A
        self.node.on_frame(can.Message(arbitration_id=codec.frame_id, data=data,
                                       is_extended_id=False))

    def sensors(self, p: float, tps2_offset: float = 0.0, *, tps1: int | None = None,
                tps2: int | None = None, current_q10: int = 0, **kw: object) -> None:
        c1 = tps_counts(p)[0] if tps1 is None else tps1
        c2 = tps_counts(p + tps2_offset)[1] if tps2 is None else tps2
        self.push(self.f.ETB_SENSORS, (0, 0, c1, c2, current_q10), "s", **kw)  # type: ignore[arg-type]

    def demand(self, pct: float) -> None:
        self.push(self.f.THROTTLE_DEMAND, (0, 0, math.floor(pct * 256 + 0.5)), "d")

    def step(self, p: float = 30.0, demand: float | None = None, *, sensors: bool = True,
             **kw: object) -> list[can.Message]:
        t = self.node.tick_count
        if sensors:
            self.sensors(p, **kw)  # type: ignore[arg-type]
        self.demand(p if demand is None else demand)
        if t % 10 == 0:
            self.push(self.f.PLANT_AUX, (0, 0, 13 * 256 + 128), "a")
        return self.node.tick()

    def to_run(self, p: float = 30.0, ticks: int = 30) -> None:
        for _ in range(ticks):
            self.step(p)
        assert self.app.state == STATE_RUN

    def act(self, out: list[can.Message]) -> dict[str, int]:
        assert out[-1].arbitration_id == self.f.ETB_ACTUATION.frame_id
        return self.f.ETB_ACTUATION.decode_dict(out[-1].data)


# =========================================================================== application
def test_init_to_run_after_20ms_of_valid_frames() -> None:
    b = Bench()
    for t in range(19):
        out = b.step(30.0)
        assert b.app.state == STATE_INIT, t
        act = b.act(out)
        assert (act["HBridgeEnable"], act["Duty"]) == (0, 0)
    out = b.step(30.0)  # tick 19: 20th valid tick
    assert b.app.state == STATE_RUN
    assert b.act(out)["HBridgeEnable"] == 1
    assert b.app.dtc.mask == 0
    assert abs(b.app.pos_q8 - 30 * 256) <= 8


def test_init_waits_for_both_sensor_and_demand_frames() -> None:
    b = Bench()
    for _ in range(50):
        t = b.node.tick_count
        b.sensors(30.0)
        if t % 10 == 0:
            b.push(b.f.PLANT_AUX, (0, 0, 14 * 256), "a")
        b.node.tick()
    assert b.app.state == STATE_INIT and b.app.dtc.mask == 0


def test_sensor_timeout_limp_exactly_10_ticks_after_last_good_frame() -> None:
    b = Bench()
    b.to_run()
    last_good = b.node.tick_count
    b.step(30.0)
    for k in range(1, 10):
        out = b.step(30.0, sensors=False)
        assert b.app.state == STATE_RUN, k
        assert b.act(out)["HBridgeEnable"] == 1
    out = b.step(30.0, sensors=False)  # last_good + 10
    assert b.app.state == STATE_LIMP
    assert b.app.limp_tick == last_good + 10
    assert b.app.dtc.is_set(DTC_SENSOR_TIMEOUT)
    rec = b.app.dtc.records[DTC_SENSOR_TIMEOUT]
    assert (rec.first_tick, rec.freeze_value) == (last_good + 10, 10)
    act = b.act(out)
    assert act["Duty"] == 0 and act["HBridgeEnable"] == 0
    assert b.app.dtc.mask == 1 << DTC_SENSOR_TIMEOUT


def test_tps2_offset_sets_plausibility_after_20ms_not_before() -> None:
    b = Bench()
    b.to_run()
    onset = b.node.tick_count
    for k in range(20):
        b.step(30.0, tps2_offset=10.0)
        assert not b.app.dtc.is_set(DTC_TPS_PLAUSIBILITY), k
        assert b.app.state == STATE_RUN, k
    out = b.step(30.0, tps2_offset=10.0)  # 21st disagreeing tick = onset + 20
    assert b.app.dtc.is_set(DTC_TPS_PLAUSIBILITY)
    rec = b.app.dtc.records[DTC_TPS_PLAUSIBILITY]
    assert rec.first_tick == onset + 20
    assert abs(rec.freeze_value + 10 * 256) <= 16  # TPS1 - TPS2 = -10 %
    assert b.app.state == STATE_LIMP
    assert b.act(out)["Duty"] == 0 and b.act(out)["HBridgeEnable"] == 0


def test_short_disagreement_is_debounced_away() -> None:
    b = Bench()
    b.to_run()
    for _ in range(5):
        for _ in range(15):
            b.step(30.0, tps2_offset=10.0)
        b.step(30.0)  # one agreeing tick resets the debounce
    assert b.app.state == STATE_RUN and b.app.dtc.mask == 0


@pytest.mark.parametrize(
    ("kw", "bit", "freeze"),
    [
        ({"tps1": 150}, DTC_TPS1_RANGE, 150),
        ({"tps1": 4000}, DTC_TPS1_RANGE, 4000),
        ({"tps2": 100}, DTC_TPS2_RANGE, 100),
        ({"tps2": 3950}, DTC_TPS2_RANGE, 3950),
    ],
)
def test_tps_out_of_range_sets_dtc_and_limp(kw: dict[str, int], bit: int, freeze: int) -> None:
    b = Bench()
    b.to_run()
    t = b.node.tick_count
    out = b.step(30.0, **kw)  # no debounce on a range fault
    assert b.app.dtc.is_set(bit)
    assert (b.app.dtc.records[bit].first_tick, b.app.dtc.records[bit].freeze_value) == (t, freeze)
    assert b.app.state == STATE_LIMP
    assert b.act(out)["Duty"] == 0 and b.act(out)["HBridgeEnable"] == 0


def test_tps_out_of_range_in_init_goes_to_limp() -> None:
    b = Bench()
    for _ in range(60):
        b.step(30.0, tps1=100)
    assert b.app.state == STATE_LIMP
    assert b.app.dtc.is_set(DTC_TPS1_RANGE)


def test_bad_crc_and_repeated_counter_are_rejected_before_the_control_code() -> None:
    b = Bench()
    b.to_run(30.0)
    com = b.app.com
    assert (com.rejected_crc(), com.rejected_counter()) == (0, 0)
    absurd = 95.0  # a position that would be impossible to miss
    poss = []
    # bad CRC instead of the good frame of this tick (counter not consumed)
    b.sensors(absurd, counter=b.ctr["s"], bad_crc=True)
    b.demand(30.0)
    b.node.tick()
    poss.append(b.app.pos_q8)
    assert com.rejected_crc() == 1
    for _ in range(3):
        b.step(30.0)
        poss.append(b.app.pos_q8)
    # replay: valid CRC but the counter of the last accepted frame
    b.sensors(absurd, counter=(b.ctr["s"] - 1) & 0x0F)
    b.demand(30.0)
    b.node.tick()
    poss.append(b.app.pos_q8)
    assert com.rejected_counter() == 1
    for _ in range(3):
        b.step(30.0)
        poss.append(b.app.pos_q8)
    assert all(abs(p - 30 * 256) <= 8 for p in poss), poss
    assert b.app.state == STATE_RUN and b.app.dtc.mask == 0
    assert (com.rejected_crc(), com.rejected_counter()) == (1, 1)
    # the counts reach ETB_DIAG (100 ms)
    while b.node.tick_count % 100:
        out = b.step(30.0)
    out = b.step(30.0)
    diag = [m for m in out if m.arbitration_id == b.f.ETB_DIAG.frame_id]
    assert len(diag) == 1
    d = b.f.ETB_DIAG.decode_dict(diag[0].data)
    assert (d["RejectedCrc"], d["RejectedCounter"], d["RxTimeouts"]) == (1, 1, 0)


def test_limp_latches_when_valid_frames_return() -> None:
    b = Bench()
    b.to_run()
    for _ in range(12):
        b.step(30.0, sensors=False)
    assert b.app.state == STATE_LIMP
    for _ in range(200):
        out = b.step(30.0)
        assert b.app.state == STATE_LIMP
        assert b.act(out)["Duty"] == 0 and b.act(out)["HBridgeEnable"] == 0
    assert abs(b.app.pos_q8 - 30 * 256) <= 8  # measurements still run in LIMP


def test_tx_schedule_status_10ms_diag_100ms_actuation_last() -> None:
    b = Bench()
    f = b.f
    ids = {f.ETB_STATUS.frame_id: "STATUS", f.ETB_STATUS2.frame_id: "STATUS2",
           f.ETB_DIAG.frame_id: "DIAG", f.ETB_ACTUATION.frame_id: "ACT"}
    rx = {fid: E2ERxState() for fid in ids}
    data_id = {c.frame_id: c.data_id for c in (f.ETB_STATUS, f.ETB_STATUS2, f.ETB_DIAG,
                                               f.ETB_ACTUATION)}
    states = set()
    for t in range(250):
        out = b.step(30.0 if t < 120 else 50.0)
        names = [ids[m.arbitration_id] for m in out]
        expected = (["STATUS", "STATUS2"] if t % 10 == 0 else []) + (
            ["DIAG"] if t % 100 == 0 else []) + ["ACT"]
        assert names == expected, t
        for m in out:  # every ECU stream is E2E-valid with consecutive counters
            assert e2e_check(rx[m.arbitration_id], m.data, data_id[m.arbitration_id]) == E2E_OK
        if t % 10 == 0:
            st_ = f.ETB_STATUS.decode_dict(out[0].data)
            assert st_["EcuState"] == b.app.state
            assert st_["PositionPct"] == b.app.pos_q8
            assert st_["DutyCmd"] == b.app.duty_q15
            states.add(st_["EcuState"])
    assert states == {STATE_INIT, STATE_RUN}


# =========================================================================== blocks
# --------------------------------------------------------------------------- PID anti-windup
PID = CAL.pid
INT_LO, INT_HI = PID.out_min_q10 << 16, PID.out_max_q10 << 16


@given(
    integ=st.integers(INT_LO, INT_HI),
    e=st.integers(-25600, 25600),
    v_ref=st.integers(-(1 << 18), 1 << 18),
    v_meas=st.integers(-(1 << 18), 1 << 18),
    sat_dir=st.sampled_from([-1, 0, 1]),
)
def test_pid_integrator_never_grows_in_the_saturated_direction(
    integ: int, e: int, v_ref: int, v_meas: int, sat_dir: int
) -> None:
    s = PidState(integ)
    out = pid_step(PID, s, e, v_ref, v_meas, sat_dir)
    if sat_dir > 0:
        assert s.int_q26 <= integ
    elif sat_dir < 0:
        assert s.int_q26 >= integ
    assert INT_LO <= s.int_q26 <= INT_HI
    assert PID.out_min_q10 <= out <= PID.out_max_q10


def test_pid_windup_scenario() -> None:
    s = PidState()
    for _ in range(5000):  # saturated upwards: a positive error must not wind up
        pid_step(PID, s, 2560, 0, 0, 1)
    assert s.int_q26 == 0
    for _ in range(5000):  # saturation lifted: integrates, clamps at the output limit
        out = pid_step(PID, s, 25600, 0, 0, 0)
    assert s.int_q26 == INT_HI and out == PID.out_max_q10
    i_before = s.int_q26
    pid_step(PID, s, -256, 0, 0, 1)  # unwinding out of the saturation is allowed
    assert s.int_q26 < i_before
    off = dataclasses.replace(PID, i_enable=0)
    pid_step(off, s, 2560, 0, 0, 0)
    assert s.int_q26 == 0  # i_enable 0 clears the integrator


def test_pid_no_derivative_kick_on_setpoint_step() -> None:
    # D acts on v_ref - v_meas only; the error step alone changes P and I, nothing else
    s1, s2 = PidState(), PidState()
    a = pid_step(PID, s1, 0, 0, 0, 0)
    b = pid_step(PID, s2, 2560, 0, 0, 0)
    up = (PID.kp_q16 * 2560 + (1 << 13)) >> 14
    ui = (((PID.ki_t_q32 * 2560 + (1 << 13)) >> 14) + (1 << 15)) >> 16
    assert (a, b) == (0, up + ui)


# --------------------------------------------------------------------------- current PI
CUR = CAL.current


@given(
    i_ref=st.integers(-8192, 8192),
    i_meas=st.integers(-32768, 32767),
    v_ref=st.integers(-(1 << 19), 1 << 19),
    vbat=st.integers(0, 65535),
    v_int=st.integers(-(1 << 26), 1 << 26),
)
def test_current_pi_duty_limit_and_conditional_integration(
    i_ref: int, i_meas: int, v_ref: int, vbat: int, v_int: int
) -> None:
    s = CurrentPiState(v_int)
    duty, sat_dir = current_pi_step(CUR, s, i_ref, i_meas, v_ref, vbat)
    lim = CUR.duty_max_q15
    assert -lim <= duty <= lim
    if sat_dir:
        assert duty == sat_dir * lim
    if sat_dir > 0:
        assert s.v_int_q16 <= v_int
    elif sat_dir < 0:
        assert s.v_int_q16 >= v_int


@given(v=st.integers(-(1 << 14), 1 << 14), vb=st.integers(0, 65535))
def test_duty_from_voltage_is_exact_with_1v_floor(v: int, vb: int) -> None:
    vb_eff = max(vb, 256)
    assert duty_from_voltage(v, vb) == math.floor(Fraction(v << 15, vb_eff) + Fraction(1, 2))


@given(v=st.integers(-(1 << 14), 1 << 14), vb=st.integers(257, 32767))
def test_battery_compensation_duty_scales_with_inverse_vbat(v: int, vb: int) -> None:
    assert abs(2 * duty_from_voltage(v, 2 * vb) - duty_from_voltage(v, vb)) <= 1


def test_battery_compensation_through_the_current_pi() -> None:
    # 1 A demand from rest: v = P 111.75 -> 112 + I 192 = 304 (V Q8) at any battery voltage
    d12, _ = current_pi_step(CUR, CurrentPiState(), 1024, 0, 0, 12 * 256)
    d24, _ = current_pi_step(CUR, CurrentPiState(), 1024, 0, 0, 24 * 256)
    d6, _ = current_pi_step(CUR, CurrentPiState(), 1024, 0, 0, 6 * 256)
    assert (d6, d12, d24) == (6485, 3243, 1621)  # 304 * 32768 / (vbat * 256), rounded half up
    big, sat_dir = current_pi_step(CUR, CurrentPiState(), 8192, -8192, 0, 6 * 256)
    assert (big, sat_dir) == (CUR.duty_max_q15, 1)


def test_pid_integrator_holds_while_the_reference_moves() -> None:
    s = PidState(int_q26=123 << 16)
    pid_step(PID, s, 2560, 1000, 0, 0)  # 10 % error during a planned move
    assert s.int_q26 == 123 << 16
    pid_step(PID, s, 2560, 0, 0, 0)  # reference at rest: integrates
    assert s.int_q26 > 123 << 16


# --------------------------------------------------------------------------- shaper
SHP = CAL.shaper


def run_shaper(start_q8: int, sp_q8: int, p=SHP) -> tuple[list[int], list[int], ShaperState]:  # type: ignore[no-untyped-def]
    s = ShaperState()
    shaper_reset(s, start_q8)
    vs, rs = [0], [s.r_q22]
    for _ in range(5000):
        shaper_step(p, s, sp_q8)
        vs.append(s.v_q22)
        rs.append(s.r_q22)
        if s.v_q22 == 0 and s.r_q22 == sp_q8 << 14:
            break
    return vs, rs, s


MOVES = [(0, 25600), (25600, 0), (2048, 2049), (7680, 15360), (12800, 12800 - 300),
         (0, 1), (20000, 5000)]


@pytest.mark.parametrize(("start", "sp"), MOVES)
def test_shaper_reaches_setpoint_exactly_within_limits(start: int, sp: int) -> None:
    vs, rs, s = run_shaper(start, sp)
    assert s.r_q22 == sp << 14 and s.v_q22 == 0  # lands exactly, at rest
    assert shaper_step(SHP, s, sp)[:2] == (sp, 0)  # and stays
    assert all(abs(v) <= SHP.vmax_q22 for v in vs)
    assert all(abs(b - a) <= SHP.vmax_q22 for a, b in zip(rs, rs[1:], strict=False))
    lo, hi = min(start, sp) << 14, max(start, sp) << 14
    assert all(lo <= r <= hi for r in rs)  # no overshoot
    for k in range(1, len(vs) - 1):  # every tick but the arrival
        dv = vs[k] - vs[k - 1]
        speeding_up = abs(vs[k]) > abs(vs[k - 1])
        assert abs(dv) <= (SHP.acc_q22 if speeding_up else SHP.dec_q22), k


@pytest.mark.parametrize(("start", "sp"), [(0, 25600), (25600, 0)])
def test_shaper_arrival_respects_dec(start: int, sp: int) -> None:
    vs, _, _ = run_shaper(start, sp)
    assert abs(vs[-1] - vs[-2]) <= SHP.dec_q22


def test_shaper_hand_sequence_first_ticks() -> None:
    # From rest towards 100 %: v = acc, 2 acc, 3 acc (188744 Q22 %/tick); r += (v + v_new) / 2
    s = ShaperState()
    shaper_reset(s, 0)
    got = [shaper_step(SHP, s, 25600) for _ in range(3)]
    # r: 94372 -> 6 (5.76), 377488 -> 23 (23.04), 849348 -> 52 (51.84) in Q8;
    # v: 188744 * 1000 / 2**14 = 11519.98 -> 11520, 23040, 34560; a: 45000 %/s^2
    assert got == [(6, 11520, 45000), (23, 23040, 45000), (52, 34560, 45000)]


def test_shaper_disabled_passes_setpoint_through() -> None:
    p = dataclasses.replace(SHP, enabled=0)
    s = ShaperState()
    shaper_reset(s, 0)
    assert shaper_step(p, s, 12345) == (12345, 0, 0)


# --------------------------------------------------------------------------- friction
FR = CAL.friction
FAST = FR.v_db_q8 + 20000


@given(v=st.integers(-(1 << 20), 1 << 20), vr=st.integers(-(1 << 20), 1 << 20),
       e=st.integers(-25600, 25600))
def test_friction_off_is_zero(v: int, vr: int, e: int) -> None:
    assert friction_comp(dataclasses.replace(FR, mode=FRICTION_OFF), v, vr, e) == 0


def test_friction_coulomb() -> None:
    p = dataclasses.replace(FR, mode=FRICTION_COULOMB)
    fc = p.fc_q10
    inside = p.v_db_q8 // 2
    assert friction_comp(p, FAST, 0, 0) == fc
    assert friction_comp(p, -FAST, 0, 0) == -fc
    assert friction_comp(p, FAST, -FAST, -2560) == fc  # measured motion wins
    assert friction_comp(p, inside, FAST, 0) == fc  # standstill: planned motion
    assert friction_comp(p, -inside, -FAST, 0) == -fc
    assert friction_comp(p, 0, 0, p.e_db_q8 + 1) == fc  # then the position error
    assert friction_comp(p, 0, 0, -p.e_db_q8 - 1) == -fc
    assert friction_comp(p, inside, p.v_db_q8, p.e_db_q8) == 0  # all inside their dead bands


def test_friction_stribeck_default_calibration() -> None:
    assert FR.mode == FRICTION_STRIBECK
    fs, fc = FR.fs_q10, FR.fc_q10
    assert friction_comp(FR, 0, FAST, 0) == fs  # breakaway: Fs, direction from v_ref
    assert friction_comp(FR, 0, -FAST, 0) == -fs
    assert friction_comp(FR, 0, 0, 1000) == fs  # or from the error
    assert friction_comp(FR, 50 * 256, 0, 0) == fc  # high speed: Fc
    assert friction_comp(FR, -50 * 256, 0, 0) == -fc


def test_friction_stribeck_curve_from_fs_to_fc() -> None:
    p = dataclasses.replace(FR, v_db_q8=0)  # expose the whole curve
    fs, fc = p.fs_q10, p.fc_q10
    span = len(p.stribeck_q15) << p.table_dx_log2
    mags = [friction_comp(p, v, 0, 0) for v in range(1, span + 64)]
    assert all(fc <= m <= fs for m in mags)
    assert all(b <= a for a, b in zip(mags, mags[1:], strict=False))  # monotone decreasing
    assert mags[0] >= fs - 2 and mags[-1] == fc
    assert [-friction_comp(p, -v, 0, 0) for v in range(1, span + 64)] == mags  # odd


# --------------------------------------------------------------------------- dual sensor
TPS = CAL.tps


@pytest.mark.parametrize("p", [0.0, 8.0, 30.0, 55.5, 100.0])
def test_dual_sensor_position(p: float) -> None:
    c1, c2 = tps_counts(p)
    pos, p1, p2, flags = dual_sensor_step(TPS, DualSensorState(), c1, c2)
    assert flags == DS_OK
    assert abs(p1 - p * 256) <= 8 and abs(p2 - p * 256) <= 8
    assert pos == (p1 + p2 + 1) >> 1


def test_dual_sensor_plausibility_debounce() -> None:
    s = DualSensorState()
    c1, _ = tps_counts(40.0)
    _, c2 = tps_counts(50.0)  # 10 % apart
    flags = [dual_sensor_step(TPS, s, c1, c2)[3] for _ in range(TPS.plaus_ticks + 3)]
    assert flags[: TPS.plaus_ticks] == [DS_OK] * TPS.plaus_ticks  # debounced
    assert flags[TPS.plaus_ticks:] == [DS_IMPLAUSIBLE] * 3  # from the (plaus_ticks + 1)th on
    a1, a2 = tps_counts(40.0)
    assert dual_sensor_step(TPS, s, a1, a2)[3] == DS_OK  # agreement resets the count
    assert s.disagree_ticks == 0
    assert dual_sensor_step(TPS, s, c1, c2)[3] == DS_OK


def test_dual_sensor_plausibility_threshold() -> None:
    s = DualSensorState()
    c1, _ = tps_counts(40.0)
    _, near = tps_counts(44.5)  # 4.5 % apart: below the 5 % limit, never counts
    for _ in range(100):
        assert dual_sensor_step(TPS, s, c1, near)[3] == DS_OK
    assert s.disagree_ticks == 0


@pytest.mark.parametrize(
    ("c1", "c2", "flags"),
    [
        (TPS.range_lo, TPS.range_hi, DS_OK),
        (TPS.range_lo - 1, 2000, DS_RANGE1),
        (TPS.range_hi + 1, 2000, DS_RANGE1),
        (2000, TPS.range_lo - 1, DS_RANGE2),
        (2000, TPS.range_hi + 1, DS_RANGE2),
        (0, 4095, DS_RANGE1 | DS_RANGE2),
    ],
)
def test_dual_sensor_range(c1: int, c2: int, flags: int) -> None:
    assert dual_sensor_step(TPS, DualSensorState(), c1, c2)[3] & ~DS_IMPLAUSIBLE == flags
