"""The winch ECU at tick level: the paper's PID, the corrections, the dither, the set-point delay,
the state machine and each DTC's reaction (frames built from dbc/winch.dbc, checked mode on)."""

from __future__ import annotations

import math

import pytest
from ecubench import WinchEcuBench
from hypothesis import given, settings
from hypothesis import strategies as st

from canlayer import checked
from firmware.common.states import STATE_INIT, STATE_LIMP, STATE_RUN
from firmware.winch.app import (
    DTC_AUX_TIMEOUT,
    DTC_ENCODER_PLAUSIBILITY,
    DTC_ENCODER_TIMEOUT,
    DTC_LINE_OVERLOAD,
    DTC_TRACKING,
)
from firmware.winch.blocks import (
    WinchPidState,
    deadband_correct,
    delay_init,
    delay_push,
    delay_sp,
    gain_correct,
    winch_pid_reset,
    winch_pid_step,
)
from firmware.winch.calibration import build_calibration, measured_speed_rps, resolve

NEUTRAL_V = (4.37 + 7.12) / 2
Q16 = 65536.0


def test_init_then_run_with_the_valve_neutral_until_then() -> None:
    b = WinchEcuBench()
    volts = [b.valve_v(b.step()) for _ in range(25)]
    assert b.app.ecu_state == STATE_RUN
    first_run = 19  # 20 ms of valid encoder and heave frames
    assert all(abs(v - NEUTRAL_V) < 1e-3 for v in volts[:first_run])


def test_pid_is_eq_2_of_the_paper() -> None:
    """Against a float implementation of eq. (2) on a random error sequence: within rounding."""
    v = resolve()
    cal = build_calibration({"u_max_v": 8.0})
    kp, ti, td, t = v["pid_kp_v_per_rev"], v["pid_ti_s"], v["pid_td_s"], 1e-3
    s = WinchPidState()
    import random

    rng = random.Random(4)
    sp = [0.02 * math.sin(k / 50) for k in range(400)]
    pv = [0.015 * math.sin(k / 47) + rng.uniform(-1e-3, 1e-3) for k in range(400)]
    winch_pid_reset(s, round((sp[0] - pv[0]) * Q16), round(pv[0] * Q16))
    ui, e_prev, pv_prev = 0.0, sp[0] - pv[0], pv[0]
    worst = 0.0
    for k in range(400):
        spq, pvq = round(sp[k] * Q16), round(pv[k] * Q16)
        e = (spq - pvq) / Q16
        ui += kp * t / ti * (e + e_prev) / 2
        u_ref = kp * e + ui - kp * td / t * (pvq / Q16 - pv_prev)
        e_prev, pv_prev = e, pvq / Q16
        u = winch_pid_step(cal.pid, s, spq, pvq, 0) / Q16
        worst = max(worst, abs(u - u_ref))
    assert worst < 1e-3  # V: far below the valve's resolution


def test_pid_anti_windup_stops_integrating_into_saturation() -> None:
    cal = build_calibration({"pid_ti_s": 0.05})
    s = WinchPidState()
    for _ in range(2000):
        winch_pid_step(cal.pid, s, int(1.0 * Q16), 0, +1)  # the valve saturated upwards
    assert s.ui_q24 <= 0
    for _ in range(2000):
        winch_pid_step(cal.pid, s, int(1.0 * Q16), 0, 0)
    assert s.ui_q24 == cal.pid.u_max_q16 << 8  # and the bound holds the integral


def test_deadband_correction_skips_the_band_without_a_jump_at_zero() -> None:
    cal = build_calibration()
    p = cal.deadband
    us = range(-int(0.2 * Q16), int(0.2 * Q16), 37)
    vs = [deadband_correct(p, u) / Q16 for u in us]
    assert all(b >= a for a, b in zip(vs, vs[1:], strict=False))  # monotonic
    steps = [b - a for a, b in zip(vs, vs[1:], strict=False)]
    assert max(steps) < 0.05  # no jump: at most the blend's slope times one step
    assert deadband_correct(p, 0) / Q16 == pytest.approx(NEUTRAL_V, abs=1e-4)
    assert deadband_correct(p, int(0.5 * Q16)) / Q16 == pytest.approx(7.12 + 0.5, abs=1e-4)
    assert deadband_correct(p, int(-0.5 * Q16)) / Q16 == pytest.approx(4.37 - 0.5, abs=1e-4)


def test_gain_correction_makes_the_measured_curve_linear() -> None:
    """Through the calibration's measured curve, the corrected voltage gives K u (the paper's
    example: -2 V linear demand is -3.6 rps)."""
    cal = build_calibration()
    v = resolve()
    for u in [x / 10 for x in range(-24, 25)]:
        w = measured_speed_rps(gain_correct(cal.gain, round(u * Q16)) / Q16, v)
        assert w == pytest.approx(1.8 * u, abs=0.01 + 0.005 * abs(u))
    w = measured_speed_rps(gain_correct(cal.gain, round(-2 * Q16)) / Q16, v)
    assert w == pytest.approx(-3.6, abs=0.02)
    for off in ({"linearize_enable": 0}, {"gain_correction_enable": 0}):
        assert gain_correct(build_calibration(off).gain, 12345) == 12345
    raw = build_calibration({"linearize_enable": 0}).deadband
    assert deadband_correct(raw, 0) == raw.mid_q16 and not raw.enable


def test_delay_line_gives_the_heave_200_ms_ago_interpolated() -> None:
    cal = build_calibration()
    s = delay_init(cal.delay)
    rev_per_m = 1 / (math.pi * 0.446)
    got, want = [], []
    for k in range(1000):
        heave = 0.001 * k  # 1 m/s ramp, sampled every 10 ms
        if k % 10 == 0:
            delay_push(cal.delay, s, math.floor(heave * 2048 + 0.5))
        got.append(delay_sp(cal.delay, s) / Q16)
        want.append(max(0.0, 0.001 * (k - 200)) * rev_per_m)
    err = max(abs(a - b) for a, b in zip(got[250:], want[250:], strict=True))
    assert err < 1e-3  # rev: the Q11 heave's resolution


def test_dither_is_the_calibrated_sine_and_off_when_disabled() -> None:
    b = WinchEcuBench({"dither_amp_v": 0.3, "dither_hz": 100})
    b.to_run()
    volts = [b.valve_v(b.step()) for _ in range(1000)]
    # at standstill the PID asks for nothing: the valve sits at the neutral, plus the dither
    dev = [v - NEUTRAL_V for v in volts]
    # the phase starts at 0 on engagement (tick 19); 10 samples a period at 100 Hz
    want = [0.3 * math.sin(2 * math.pi * 100 * (k + 11) / 1000) for k in range(1000)]
    # within one table step (2 pi / 256 of phase: 7.4 mV at 0.3 V) and the Q12 output
    assert max(abs(a - w) for a, w in zip(dev, want, strict=True)) < 0.008
    b = WinchEcuBench({"dither_enable": 0})
    b.to_run()
    assert max(abs(b.valve_v(b.step()) - NEUTRAL_V) for _ in range(50)) < 2 / 4096  # Q12


def test_encoder_timeout_is_limp_with_the_valve_neutral() -> None:
    b = WinchEcuBench({"dither_enable": 0})
    b.to_run()
    volts = [b.valve_v(b.step(encoder=False)) for _ in range(15)]
    assert b.app.ecu_state == STATE_LIMP
    assert b.app.dtc.is_set(DTC_ENCODER_TIMEOUT)
    assert volts[-1] == pytest.approx(NEUTRAL_V, abs=1e-3)


def test_encoder_jump_is_an_implausible_step_limp() -> None:
    b = WinchEcuBench()
    b.to_run()
    b.step(count=10)
    assert b.app.ecu_state == STATE_RUN  # 10 counts in 1 ms = 2.4 rps: plausible
    b.step(count=10 + 500)
    assert b.app.dtc.is_set(DTC_ENCODER_PLAUSIBILITY)
    assert b.app.ecu_state == STATE_LIMP
    assert b.app.dtc.records[DTC_ENCODER_PLAUSIBILITY].freeze_value == 500


def test_a_lasting_deviation_is_limp() -> None:
    b = WinchEcuBench({"track_limit_rev": 0.1, "track_limit_ms": 50, "sp_delay_ms": 0})
    b.to_run()
    heave = 0.2 * math.pi * 0.446  # 0.2 rev of set point the motor never follows
    for _ in range(49):
        b.step(heave_m=heave)
    assert b.app.ecu_state == STATE_RUN
    for _ in range(20):
        out = b.step(heave_m=heave)
    assert b.app.dtc.is_set(DTC_TRACKING) and b.app.ecu_state == STATE_LIMP
    assert b.valve_v(out) == pytest.approx(NEUTRAL_V, abs=1e-3)


def test_overload_is_limp_and_a_stale_load_pin_is_not() -> None:
    b = WinchEcuBench()
    b.to_run()
    for _ in range(20):
        b.step(tension_n=25000)
    assert b.app.dtc.is_set(DTC_LINE_OVERLOAD) and b.app.ecu_state == STATE_LIMP
    b = WinchEcuBench()
    b.to_run()
    aux = b.spec["WINCH_AUX"].frame_id
    b.bus.deliver = (lambda f, d=b.node.on_frame: None if f.arbitration_id == aux else d(f))
    for _ in range(150):
        b.step()
    assert b.app.dtc.is_set(DTC_AUX_TIMEOUT) and b.app.ecu_state == STATE_RUN


def test_init_holds_without_heave() -> None:
    b = WinchEcuBench()
    for _ in range(50):
        b.step(heave=False)
    assert b.app.ecu_state == STATE_INIT


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-(1 << 31), (1 << 31) - 1),
                          st.floats(-16, 15.99), st.integers(0, 65535)), min_size=30,
                max_size=60))
def test_any_inputs_keep_the_widths(frames: list[tuple[int, float, int]]) -> None:
    """Checked mode: whatever the bus delivers, no integer leaves its declared width."""
    b = WinchEcuBench()
    checked.reset()
    for count, heave, tension in frames:
        b.step(count=count, heave_m=heave, tension_n=tension)
    assert checked.violations() == []
    assert b.node.executive.task_errors == 0
