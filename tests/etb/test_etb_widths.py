"""The throttle's tick code at the extremes of its declared widths, width-checked.

The suite runs width-checked (tests/conftest.py), so any intermediate outside I64 or any value
stored outside its declared width raises ``WidthError`` here. Hypothesis drives each block with
inputs at the ends of their declared widths, from states the block itself reaches, under
calibrations drawn across the parameter ranges; then the whole application with hostile frames
(every raw value a signal can carry).
"""

from __future__ import annotations

import pytest
from ecubench import EcuBench
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from canlayer import checked
from canlayer.intwidth import WIDTH_RANGES
from canlayer.params import CalibrationError
from firmware.common.blocks.feedforward import inertia_ff
from firmware.common.blocks.friction import friction_comp, plate_velocity_step
from firmware.common.blocks.pid import PidState, pid_step
from firmware.common.blocks.shaper import ShaperState, shaper_reset, shaper_step
from firmware.common.blocks.velocity import VelocityState, velocity_step
from firmware.common.states import STATE_INIT, STATE_LIMP, STATE_RUN
from firmware.etb.blocks import (
    CurrentPiState,
    DualSensorState,
    current_pi_step,
    dual_sensor_step,
    spring_ff,
)
from firmware.etb.calibration import PARAMS, build_calibration

pytestmark = pytest.mark.skipif(not checked.is_active(), reason="needs HIL_FXP_CHECK=1")


def width(name: str) -> st.SearchStrategy[int]:
    lo, hi = WIDTH_RANGES[name]
    specials = [lo, lo + 1, -1, 0, 1, hi - 1, hi]
    return st.one_of(st.integers(lo, hi), st.sampled_from([v for v in specials if lo <= v <= hi]))


def param_value(name: str) -> st.SearchStrategy[float]:
    p = PARAMS[name]
    return st.one_of(st.sampled_from([p.lo, p.hi]), st.floats(p.lo, p.hi))


TUNED = ("pos_bandwidth_hz", "pos_phase_margin_deg", "pos_loop_delay_ms", "i_limit_a",
         "shaper_vmax_pct_s", "shaper_acc_pct_s2", "shaper_dec_pct_s2", "gth_b", "gth_a1",
         "gth_a0", "motor_r_ohm", "motor_l_mh", "motor_kemf_v_pct_s", "cur_pole", "duty_max",
         "ff_spring_k_a_pct", "ff_preload_a", "friction_fs_a", "friction_v_db_pct_s",
         "vel_fric_tau_ms")


@st.composite
def calibrations(draw: st.DrawFn):  # type: ignore[no-untyped-def]
    """A calibration built from values across the declared ranges (refused builds skipped)."""
    names = draw(st.lists(st.sampled_from(TUNED), max_size=6, unique=True))
    overrides = {n: draw(param_value(n)) for n in names}
    try:
        return build_calibration(overrides)
    except CalibrationError:
        assume(False)


SLOW = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
STEPS = st.lists(st.tuples(width("I16"), st.booleans()), min_size=1, max_size=40)


@SLOW
@given(cal=calibrations(), steps=STEPS)
def test_velocity_estimate(cal, steps) -> None:  # type: ignore[no-untyped-def]
    for p in (cal.vel_d, cal.vel_fric):
        s = VelocityState()
        for pos, fresh in steps:
            v = velocity_step(p, s, pos, fresh)
            assert WIDTH_RANGES["I32"][0] <= v <= WIDTH_RANGES["I32"][1]


@SLOW
@given(cal=calibrations(), start=width("I16"), targets=st.lists(width("I16"), max_size=30))
def test_shaper(cal, start, targets) -> None:  # type: ignore[no-untyped-def]
    s = ShaperState()
    shaper_reset(s, start)
    for sp in targets:
        for _ in range(5):
            r, v, a = shaper_step(cal.shaper, s, sp)


@SLOW
@given(cal=calibrations(), steps=st.lists(
    st.tuples(width("I32"), width("I32"), width("I32"), st.sampled_from([-1, 0, 1])),
    min_size=1, max_size=30))
def test_pid(cal, steps) -> None:  # type: ignore[no-untyped-def]
    s = PidState()
    for e, v_ref, v_meas, sat_dir in steps:
        out = pid_step(cal.pid, s, e, v_ref, v_meas, sat_dir)
        assert cal.pid.out_min_q10 <= out <= cal.pid.out_max_q10


@SLOW
@given(cal=calibrations(), steps=st.lists(
    st.tuples(width("I32"), width("I16"), width("I32"), width("U16")), min_size=1,
    max_size=30))
def test_current_loop(cal, steps) -> None:  # type: ignore[no-untyped-def]
    s = CurrentPiState()
    for i_ref, i_meas, v_ref, vbat in steps:
        duty, _ = current_pi_step(cal.current, s, i_ref, i_meas, v_ref, vbat)
        assert abs(duty) <= cal.current.duty_max_q15


@SLOW
@given(cal=calibrations(), r=width("I16"), v=width("I32"), a=width("I32"),
       e=width("I32"), v_meas=width("I32"), v_plan=width("I32"), plan=width("I64"))
def test_feedforwards_and_friction(cal, r, v, a, e, v_meas, v_plan, plan) -> None:  # type: ignore[no-untyped-def]
    spring_ff(cal.spring, r)
    inertia_ff(cal.inertia, v, a)
    assert abs(friction_comp(cal.friction, v_meas, v, e, v_plan)) <= max(
        cal.friction.fc_q10, cal.friction.fs_q10)
    state = plate_velocity_step(cal.friction, plan >> 24, v)  # |state| <= 2^39: an I32 << 8
    assert WIDTH_RANGES["I64"][0] <= state <= WIDTH_RANGES["I64"][1]


@SLOW
@given(cal=calibrations(), counts=st.lists(st.tuples(width("U16"), width("U16")), min_size=1,
                                           max_size=40))
def test_dual_sensor(cal, counts) -> None:  # type: ignore[no-untyped-def]
    s = DualSensorState()
    for c1, c2 in counts:
        dual_sensor_step(cal.tps, s, c1, c2)


FRAME = st.tuples(width("U16").map(lambda x: x & 0xFFF), width("U16").map(lambda x: x & 0xFFF),
                  width("I16"), width("U16"), width("U16"), st.integers(0, 3))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames=st.lists(FRAME, min_size=20, max_size=120))
def test_the_application_with_any_raw_values_on_its_frames(frames) -> None:  # type: ignore[no-untyped-def]
    """Every value each received signal can carry (TPS 12 bit, current and demand and battery
    over their whole raw range, frames dropped at random): the tick never leaves its widths,
    never raises, and its outputs stay inside their signals' ranges."""
    b = EcuBench()
    checked.reset()
    for k, (t1, t2, cur, dem, vbat, drop) in enumerate(frames):
        if k < 25:  # a valid start, so RUN is reached and the control code runs too
            b.step(40.0)
            continue
        if drop != 1:
            b.sensors(0.0, tps1=t1, tps2=t2, current_q10=cur)
        if drop != 2:
            b.bus.send("THROTTLE_DEMAND", DemandPct=dem)
        if drop == 3:
            b.aux(vbat)
        out = b.node.tick()
        act = b.act(out)
        assert -32768 <= act["Duty"] <= 32767 and act["HBridgeEnable"] in (0, 1)
        assert b.app.ecu_state in (STATE_INIT, STATE_RUN, STATE_LIMP)
    assert checked.violations() == []
    assert b.node.executive.task_errors == 0
