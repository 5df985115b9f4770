"""The control blocks with the ETB calibration: the generic ones (firmware/common/blocks: PID,
shaper, friction) and the throttle's own (firmware/etb/blocks.py: current PI, dual TPS).
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import pytest
from ecubench import tps_counts
from hypothesis import given
from hypothesis import strategies as st

from firmware.common.blocks.friction import (
    FRICTION_COULOMB,
    FRICTION_OFF,
    FRICTION_STRIBECK,
    friction_comp,
)
from firmware.common.blocks.pid import PidState, pid_step
from firmware.common.blocks.shaper import ShaperState, shaper_reset, shaper_step
from firmware.common.blocks.velocity import VelocityState, velocity_step
from firmware.etb.blocks import (
    DS_IMPLAUSIBLE,
    DS_OK,
    DS_RANGE1,
    DS_RANGE2,
    CurrentPiState,
    DualSensorState,
    current_pi_step,
    dual_sensor_step,
    duty_from_voltage,
)
from firmware.etb.calibration import PARAMS, build_calibration

CAL = build_calibration()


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
    p = dataclasses.replace(SHP, acc_q22=188744)  # 45000 %/s^2, not the default: hand values
    s = ShaperState()
    shaper_reset(s, 0)
    got = [shaper_step(p, s, 25600) for _ in range(3)]
    # r: 94372 -> 6 (5.76), 377488 -> 23 (23.04), 849348 -> 52 (51.84) in Q8;
    # v: 188744 * 1000 / 2**14 = 11519.98 -> 11520, 23040, 34560; a: 45000 %/s^2
    assert got == [(6, 11520, 45000), (23, 23040, 45000), (52, 34560, 45000)]


def test_shaper_disabled_passes_setpoint_through() -> None:
    p = dataclasses.replace(SHP, enabled=0)
    s = ShaperState()
    shaper_reset(s, 0)
    assert shaper_step(p, s, 12345) == (12345, 0, 0)


# --------------------------------------------------------------------------- velocity
def test_velocity_holds_over_a_missing_sample_and_spreads_the_catch_up() -> None:
    """A held (not fresh) position is not a new sample: no dip to zero, no catch-up spike.

    The plate moves 1 % per tick (1000 %/s); ticks 20..25 bring no new sample (a rejected
    or late frame leaves the old position in the mailbox). Fed as fresh samples, the raw
    differences would read 0 for 6 ticks and then 7000 %/s.
    """
    p = CAL.vel_d
    s_gap, s_ref = VelocityState(), VelocityState()
    out_gap, out_ref = [], []
    held = 0
    for k in range(40):
        pos = k * 256
        fresh = not 20 <= k <= 25
        held = pos if fresh else held
        out_gap.append(velocity_step(p, s_gap, held, fresh))
        out_ref.append(velocity_step(p, s_ref, pos))
    v = 1000 * 256
    assert abs(out_ref[19] - v) <= 256  # settled at 1000 %/s (+-1 %/s)
    assert out_gap[20:26] == [out_gap[19]] * 6  # held over the gap
    # the 7-tick difference / 7 is the true speed: the filter sees the same input sequence,
    # only without the 6 missing samples
    assert out_gap[26:] == out_ref[20:34]
    naive = VelocityState()  # the old behaviour: held samples fed as new ones
    spikes = [velocity_step(p, naive, k * 256 if not 20 <= k <= 25 else 19 * 256)
              for k in range(27)]
    assert spikes[25] < v // 4 and spikes[26] > 2 * v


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
    assert friction_comp(FR, 0, 0, 1000) == fs  # at rest, breakaway from the error: Fs
    assert friction_comp(FR, 0, 0, -1000) == -fs
    # inside the dead band the curve is read at the planned plate velocity (v_ref if not given)
    assert friction_comp(FR, 0, FAST, 0) == fc  # the plan moves fast: Fc, direction from v_ref
    assert friction_comp(FR, 0, -FAST, 0) == -fc
    assert friction_comp(FR, 0, FAST, 0, 0) == fs  # the planned plate has not started yet
    assert friction_comp(FR, 0, -FAST, 0, 0) == -fs
    assert friction_comp(FR, 50 * 256, 0, 0) == fc  # high measured speed: Fc
    assert friction_comp(FR, -50 * 256, 0, 0) == -fc


VS_Q8 = round(PARAMS.resolve()["friction_vs_pct_s"] * 256)  # 179: 0.7 %/s


@pytest.mark.parametrize("v_meas", [0, FR.v_db_q8 // 2, -FR.v_db_q8 // 2, FR.v_db_q8])
@pytest.mark.parametrize("sign", [1, -1])
def test_friction_stribeck_curve_acts_in_the_dead_band(v_meas: int, sign: int) -> None:
    """Default calibration: with the measured speed inside the 20 %/s dead band (which the
    curve, gone by 3 vs = 2.1 %/s, cannot be read from), sweeping the planned velocity through
    0..3 vs walks the whole curve from Fs down to Fc instead of giving Fs alone."""
    fs, fc = FR.fs_q10, FR.fc_q10
    e = sign * (FR.e_db_q8 + 256)  # plate 1 % behind: the direction comes from the error
    mags = [sign * friction_comp(FR, v_meas, sign * v, e) for v in range(3 * VS_Q8 + 1)]
    assert len(set(mags)) > 2
    assert len(set(mags)) > 100  # it really is the curve, not a few steps
    assert mags[0] == fs and abs(mags[-1] - fc) <= 1
    assert all(fc <= m <= fs for m in mags)
    assert all(b <= a for a, b in zip(mags, mags[1:], strict=False))  # monotone
    assert abs(mags[VS_Q8] - (fc + (fs - fc) * math.exp(-1.0))) <= 2  # exp(-(v/vs)^2)
    # the planned plate velocity, when given, is what the curve is read at
    assert [sign * friction_comp(FR, v_meas, 0, e, sign * v)
            for v in range(3 * VS_Q8 + 1)] == mags
    # Coulomb mode gives Fc for the same inputs
    p = dataclasses.replace(FR, mode=FRICTION_COULOMB)
    assert {sign * friction_comp(p, v_meas, sign * v, e) for v in range(3 * VS_Q8 + 1)} == {fc}


@given(v_meas=st.integers(-(1 << 20), 1 << 20), v_ref=st.integers(-(1 << 20), 1 << 20),
       e=st.integers(-25600, 25600), v_plan=st.integers(10 * VS_Q8, 1 << 20),
       plan_sign=st.sampled_from([1, -1]))
def test_friction_stribeck_is_coulomb_well_above_vs(
    v_meas: int, v_ref: int, e: int, v_plan: int, plan_sign: int
) -> None:
    """For speeds of 10 vs and more (measured, or planned inside the dead band) the curve is
    flat at Fc: the Stribeck compensator equals the Coulomb one."""
    coulomb = dataclasses.replace(FR, mode=FRICTION_COULOMB)
    if -FR.v_db_q8 <= v_meas <= FR.v_db_q8:
        args = (v_meas, v_ref, e, plan_sign * v_plan)  # speed from the planned velocity
    else:
        args = (v_meas, v_ref, e, None)  # from the measured one (> 20 %/s = 29 vs)
    assert friction_comp(FR, *args) == friction_comp(coulomb, *args)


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
