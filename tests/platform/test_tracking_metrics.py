"""Tests for hil.etb.tracking on synthetic traces with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.etb.tracking import (
    Step,
    compute_metrics,
    crossing_time_ms,
    detect_steps,
    evaluated_mask,
    overshoot_pct,
    rise_time_ms,
    settling_time_ms,
    steady_state_error_pct,
    step_window,
    stick_time_ms,
    stick_times_ms,
    still_runs,
)

STEP_TICK = 300  # the step profiles switch 10 -> 80 % at t = 0.3 s


def _ticks(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.float64)


def _step_setpoint(n: int, lo: float = 10.0, hi: float = 80.0, at: int = STEP_TICK) -> np.ndarray:
    sp = np.full(n, lo)
    sp[at:] = hi
    return sp


def _first_order(n: int, tau_ms: float, lo: float = 10.0, hi: float = 80.0) -> np.ndarray:
    k = _ticks(n) - STEP_TICK
    return np.where(k < 0, lo, lo + (hi - lo) * (1.0 - np.exp(-np.maximum(k, 0) / tau_ms)))


def _second_order(n: int, zeta: float, fn_hz: float, lo: float, hi: float) -> np.ndarray:
    wn = 2 * math.pi * fn_hz
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.maximum(_ticks(n) - STEP_TICK, 0) / 1000.0
    x = 1 - np.exp(-zeta * wn * t) / math.sqrt(1 - zeta**2) * np.sin(wd * t + math.acos(zeta))
    return np.where(_ticks(n) < STEP_TICK, lo, lo + (hi - lo) * x)


# --------------------------------------------------------------------------- helpers


def test_evaluated_mask_skips_first_300_ms_and_non_run() -> None:
    t = _ticks(1000) + 5000.0  # the hold is relative to the trace start
    run = np.ones(1000, bool)
    run[600:700] = False
    ev = evaluated_mask(t, run)
    assert not ev[:300].any()
    assert ev[300:600].all() and not ev[600:700].any() and ev[700:].all()
    assert evaluated_mask(t).sum() == 700


def test_detect_steps_merges_within_5_ms() -> None:
    sp = np.full(100, 10.0)
    sp[20:] = 30.0
    sp[25:] = 50.0  # 5 ticks after the first change: merged
    sp[60:] = 40.0
    sp[66:] = 45.0  # 6 ticks later: separate step
    sp[80:] = 45.9  # change of 0.9 %: not a step
    assert detect_steps(sp) == [
        Step(20, 25, 10.0, 50.0),
        Step(60, 60, 50.0, 40.0),
        Step(66, 66, 40.0, 45.0),
    ]
    assert detect_steps(np.linspace(0, 99, 100)) == []  # 1 %/tick ramp is not a step
    assert detect_steps(np.full(10, 3.0)) == []


def test_step_window() -> None:
    ev = np.ones(100, bool)
    ev[70:80] = False
    assert step_window(10, None, ev) == 70
    assert step_window(10, 40, ev) == 40
    assert step_window(80, None, ev) == 100


def test_crossing_time_interpolates() -> None:
    t = _ticks(5) * 2.0  # 0, 2, 4, 6, 8 ms
    y = np.array([0.0, 0.2, 0.6, 1.0, 1.0])
    assert crossing_time_ms(t, y, 0.4) == pytest.approx(3.0)
    assert crossing_time_ms(t, y, 0.6) == pytest.approx(4.0)
    assert crossing_time_ms(t, y, 0.0) == 0.0
    assert crossing_time_ms(t, y, 1.1) is None


def test_rise_time_linear_ramp_both_directions() -> None:
    t = _ticks(200)
    up = np.clip(t - 50, 0, 100) * 0.5 + 20.0  # 20 -> 70 % over 100 ms
    assert rise_time_ms(t, up, 20.0, 70.0) == pytest.approx(80.0)
    down = 90.0 - np.clip(t - 50, 0, 100) * 0.8  # 90 -> 10 % over 100 ms
    assert rise_time_ms(t, down, 90.0, 10.0) == pytest.approx(80.0)
    assert rise_time_ms(t, np.full(200, 20.0), 20.0, 70.0) is None  # never rises
    assert rise_time_ms(t, up, 20.0, 20.0) is None


def test_overshoot_helper() -> None:
    assert overshoot_pct(np.array([10.0, 50.0, 85.0, 80.0]), 10.0, 80.0) == pytest.approx(
        5 / 70 * 100
    )
    assert overshoot_pct(np.array([10.0, 50.0, 79.0]), 10.0, 80.0) == 0.0
    # Downward step undershooting below the new setpoint is overshoot too.
    assert overshoot_pct(np.array([80.0, 30.0, 5.0, 12.0]), 80.0, 10.0) == pytest.approx(
        5 / 70 * 100
    )
    assert overshoot_pct(np.array([]), 10.0, 80.0) is None


def test_settling_helper() -> None:
    t = _ticks(10)
    err = np.array([10.0, 5.0, 3.0, 0.5, 1.5, 0.5, 0.2, -0.9, 0.1, 0.0])
    assert settling_time_ms(t, err, 1.0) == 5.0  # last |err| > 1 at tick 4
    assert settling_time_ms(t, err, 20.0) == 0.0
    assert settling_time_ms(t, np.append(err, 2.0), 1.0) is None  # out of band at the end
    assert settling_time_ms(t[:0], err[:0], 1.0) is None


def test_steady_state_helper_uses_last_100_ms() -> None:
    t = _ticks(300)
    sp = np.full(300, 50.0)
    pos = np.full(300, 40.0)
    pos[200:] = 49.0  # last 100 ticks
    assert steady_state_error_pct(t, sp, pos) == pytest.approx(1.0)
    assert steady_state_error_pct(t[:50], sp[:50], pos[:50]) == pytest.approx(10.0)


def test_still_runs_and_stick_time_helper() -> None:
    t = _ticks(20)
    pos = np.arange(20, dtype=float)
    pos[5:11] = 5.0  # still ticks 6..10
    pos[15:] = 15.0  # still ticks 16..19
    assert still_runs(t, pos, 0.5) == [(6, 10), (16, 19)]
    ev = np.ones(20, bool)
    ev[8] = False  # ticks 8 and 9 need tick 8 and its predecessor evaluated
    assert still_runs(t, pos, 0.5, ev) == [(6, 7), (10, 10), (16, 19)]
    sp = np.arange(20, dtype=float) * 0.1  # setpoint ramps 0.1 %/ms
    # Still from t=5 to t=10; setpoint is 0.2 % away from sp[5] at t=7.
    assert stick_time_ms(t, sp, (6, 10), 0.2) == pytest.approx(3.0)
    assert stick_time_ms(t, np.full(20, 1.0), (6, 10), 0.2) == 0.0
    assert stick_times_ms(t, sp, pos, 0.5, 0.2) == pytest.approx([3.0, 2.0])


def test_still_threshold_is_velocity_times_tick() -> None:
    t = _ticks(10)
    pos = np.cumsum(np.full(10, 0.0004))  # 0.4 %/s: still at the default 0.5 %/s
    assert still_runs(t, pos, 0.5) == [(1, 9)]
    assert still_runs(t, pos, 0.3) == []


# --------------------------------------------------------------------------- compute_metrics


def test_first_order_rise_time_is_tau_ln9() -> None:
    n, tau = 2000, 25.0
    m = compute_metrics(_ticks(n), _step_setpoint(n), _first_order(n, tau))
    assert m["step_from_pct"] == 10.0 and m["step_to_pct"] == 80.0
    assert m["step_t_ms"] == 300.0
    assert m["rise_time_ms"] == pytest.approx(tau * math.log(9), abs=1.0)
    assert m["overshoot_pct"] == 0.0
    # Error 70 * exp(-t/tau) enters the 2 % band (1.4 %) at t = tau * ln 50 = 97.8 ms.
    assert m["settling_time_ms"] == pytest.approx(tau * math.log(50), abs=1.0)
    assert m["settling_band_pct"] == 2.0
    assert m["steady_state_error_pct"] == pytest.approx(0.0, abs=1e-6)
    assert m["max_abs_error_pct"] == pytest.approx(70.0)


@pytest.mark.parametrize("tau", [3.0, 10.0, 80.0])
def test_first_order_rise_time_other_taus(tau: float) -> None:
    n = 2000
    m = compute_metrics(_ticks(n), _step_setpoint(n), _first_order(n, tau))
    assert m["rise_time_ms"] == pytest.approx(tau * math.log(9), abs=1.0)


def test_downward_first_order_step() -> None:
    n, tau = 2000, 20.0
    sp = _step_setpoint(n, 80.0, 10.0)
    m = compute_metrics(_ticks(n), sp, _first_order(n, tau, 80.0, 10.0))
    assert (m["step_from_pct"], m["step_to_pct"]) == (80.0, 10.0)
    assert m["rise_time_ms"] == pytest.approx(tau * math.log(9), abs=1.0)
    assert m["overshoot_pct"] == 0.0


def test_second_order_overshoot_zeta_half() -> None:
    n, zeta = 3000, 0.5
    pos = _second_order(n, zeta, 5.0, 10.0, 80.0)
    m = compute_metrics(_ticks(n), _step_setpoint(n), pos)
    expected = 100.0 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert expected == pytest.approx(16.3, abs=0.05)
    assert m["overshoot_pct"] == pytest.approx(expected, abs=0.1)
    # 2 % settling of a second-order system: envelope exp(-zeta wn t)/sqrt(1-zeta^2) <= 0.02
    # bounds it from above; it is at least the peak time pi / wd.
    wn = 2 * math.pi * 5.0
    upper = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn) * 1000
    assert math.pi / (wn * math.sqrt(1 - zeta**2)) * 1000 < m["settling_time_ms"] <= upper + 1


def test_steady_state_error_of_constant_bias() -> None:
    n, bias = 2000, 1.5
    pos = _first_order(n, 15.0) - bias
    m = compute_metrics(_ticks(n), _step_setpoint(n), pos)
    assert m["steady_state_error_pct"] == pytest.approx(bias, abs=1e-6)
    assert m["rms_error_pct"] > bias
    # 1.5 % bias exceeds the 2 % band of a 70 % step (1.4 %): never settles.
    assert m["settling_time_ms"] is None
    m5 = compute_metrics(_ticks(n), _step_setpoint(n), pos, settle_band_pct=5.0)
    assert m5["settling_time_ms"] is not None and m5["settling_band_pct"] == 5.0


def test_constant_error_metrics() -> None:
    n = 1000
    sp = np.full(n, 40.0)
    pos = np.full(n, 37.0)
    pos[:300] = 0.0  # ignored: first 0.3 s
    m = compute_metrics(_ticks(n), sp, pos)
    assert m["rms_error_pct"] == pytest.approx(3.0)
    assert m["max_abs_error_pct"] == pytest.approx(3.0)


def test_no_step_gives_none() -> None:
    n = 3000
    t = _ticks(n)
    sp = 50 + 30 * np.sin(2 * np.pi * t / 1000.0)  # at most 0.19 %/tick
    m = compute_metrics(t, sp, sp - 0.5)
    for key in (
        "step_from_pct",
        "step_to_pct",
        "rise_time_ms",
        "overshoot_pct",
        "settling_time_ms",
        "steady_state_error_pct",
    ):
        assert m[key] is None, key
    assert m["rms_error_pct"] == pytest.approx(0.5)
    assert m["max_stick_ms"] == 0.0 and m["stick_events"] == 0


def test_largest_step_and_window_until_next_step() -> None:
    n = 3000
    sp = np.full(n, 10.0)
    sp[300:] = 30.0
    sp[1000:] = 90.0  # largest: 30 -> 90
    sp[2000:] = 60.0
    pos = sp.copy()
    pos[1000:1100] = 30.0 + np.arange(100) * 0.6  # 100 ms linear ramp 30 -> 90
    pos[1500:2000] = 88.0  # offset in the window's last 100 ms
    m = compute_metrics(_ticks(n), sp, pos)
    assert (m["step_from_pct"], m["step_to_pct"], m["step_t_ms"]) == (30.0, 90.0, 1000.0)
    assert m["rise_time_ms"] == pytest.approx(80.0, abs=0.01)
    assert m["steady_state_error_pct"] == pytest.approx(2.0)


def test_step_outside_run_is_ignored() -> None:
    n = 2000
    sp = _step_setpoint(n, 10.0, 60.0, at=500)
    sp[1200:] = 20.0
    run = np.ones(n, bool)
    run[400:700] = False  # the 10 -> 60 step happens in LIMP
    m = compute_metrics(_ticks(n), sp, sp, run)
    assert (m["step_from_pct"], m["step_to_pct"]) == (60.0, 20.0)


def test_errors_only_in_run() -> None:
    n = 2000
    sp = np.full(n, 50.0)
    pos = sp.copy()
    pos[1000:1200] = 8.0  # limp-home spring rest
    run = np.ones(n, bool)
    run[1000:1200] = False
    assert compute_metrics(_ticks(n), sp, pos, run)["max_abs_error_pct"] == 0.0
    assert compute_metrics(_ticks(n), sp, pos)["max_abs_error_pct"] == pytest.approx(42.0)
    none = compute_metrics(_ticks(n), sp, pos, np.zeros(n, bool))
    assert none["rms_error_pct"] is None and none["max_abs_error_pct"] is None


def _ramp_with_freeze(n: int, rate_pct_ms: float, k0: int, frozen_ms: int) -> tuple:
    """Setpoint ramps from 10 % at ``rate_pct_ms``; the position follows it exactly but
    stands still from tick k0 to tick k0 + frozen_ms (frozen_ms ms), then catches up."""
    t = _ticks(n)
    sp = 10.0 + np.maximum(t - 500, 0) * rate_pct_ms
    pos = sp.copy()
    pos[k0 : k0 + frozen_ms + 1] = sp[k0]
    return t, sp, pos


def test_stick_37_ms_while_setpoint_ramps() -> None:
    t, sp, pos = _ramp_with_freeze(1500, 0.5, 800, 37)
    m = compute_metrics(t, sp, pos)
    assert m["max_stick_ms"] == pytest.approx(37.0, abs=1.0)
    assert m["stick_events"] == 1


def test_stick_slow_ramp_counts_from_move_threshold() -> None:
    # At 0.05 %/ms the setpoint needs 4 ms to move 0.2 %: 37 - 4 = 33 ms.
    t, sp, pos = _ramp_with_freeze(1500, 0.05, 800, 37)
    assert compute_metrics(t, sp, pos)["max_stick_ms"] == pytest.approx(33.0, abs=0.01)
    assert compute_metrics(t, sp, pos, stick_move_pct=1.0)["max_stick_ms"] == pytest.approx(17.0)


def test_frozen_position_constant_setpoint_is_not_stick() -> None:
    n = 1500
    t = _ticks(n)
    sp = np.full(n, 35.0)
    pos = np.full(n, 34.9)  # frozen for the whole run
    m = compute_metrics(t, sp, pos)
    assert m["max_stick_ms"] == 0.0
    assert m["stick_events"] == 0


def test_stick_in_limp_is_ignored_and_events_counted() -> None:
    n = 3000
    t, sp, pos = _ramp_with_freeze(n, 0.02, 800, 30)  # 30 - 10 = 20 ms stick
    pos[1500:1504] = pos[1500]  # 3 ms still: 3 - 10 -> 0 (below the move threshold)
    pos[2000:2301] = 8.0  # LIMP: plate at spring rest, setpoint moving
    run = np.ones(n, bool)
    run[2000:2301] = False
    m = compute_metrics(t, sp, pos, run)
    assert m["max_stick_ms"] == pytest.approx(20.0, abs=0.01)
    assert m["stick_events"] == 1
    assert compute_metrics(t, sp, pos)["max_stick_ms"] > 250.0  # without the mask


def test_result_is_json_serialisable_python_types() -> None:
    n = 1500
    m = compute_metrics(_ticks(n), _step_setpoint(n), _first_order(n, 20.0))
    json.dumps(m)
    for k, v in m.items():
        assert v is None or type(v) in (float, int), (k, type(v))
    assert type(m["stick_events"]) is int


def test_input_validation() -> None:
    with pytest.raises(ValueError, match="pos_pct"):
        compute_metrics(_ticks(10), np.zeros(10), np.zeros(9))
    with pytest.raises(ValueError, match="run_mask"):
        compute_metrics(_ticks(10), np.zeros(10), np.zeros(10), np.ones(3, bool))
