"""Tests for hil.winch.metrics on synthetic traces with known answers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.winch.metrics import (
    COLUMNS,
    METRIC_START_S,
    PAPER_MPC_STD_CM,
    PAPER_PID_STD_CM,
    hysteresis_width_v,
    winch_metrics,
)
from hil.winch.profiles import make_profile
from plant_emulator.trace import ArrayTrace, TraceReader, TraceWriter

STATES = {"INIT": 0, "RUN": 1, "LIMP": 2}
VALUES = {"sp_delay_ms": 200, "drum_diameter_m": 0.446}
PLANT = {"drum_diameter_m": 0.446}
CM_PER_REV = math.pi * 0.446 * 100.0
DEAD_BAND_V = (4.37, 7.12)


def _known_error(n: int) -> np.ndarray:
    """A tracking error with a known std: a 0.3 Hz sine of 0.02 rev plus a 0.005 rev offset."""
    t = np.arange(n) * 1e-3
    return 0.005 + 0.02 * np.sin(2 * np.pi * 0.3 * t)


def _trace(duration_s: float = 60.0, delay: int = 200, run_from_s: float = 1.0) -> dict:
    """A winch trace whose motor follows the testcase heave delayed by ``delay`` ticks, less
    :func:`_known_error`; the ECU in INIT for the first ``run_from_s``."""
    n = round(duration_s * 1000)
    sp_rev = make_profile("testcase", duration_s) / (math.pi * 0.446)
    ref = np.concatenate((np.zeros(delay), sp_rev[: n - delay]))
    pos = ref - _known_error(n)
    speed = np.gradient(pos) * 1000.0
    state = np.full(n, STATES["RUN"], dtype=np.float64)
    state[: round(run_from_s * 1000)] = STATES["INIT"]
    return {
        "t_ms": np.arange(n, dtype=np.float64),
        "sp_rev": sp_rev,
        "pos_rev": pos,
        "ecu_state": state,
        "speed_rps": speed,
        "line_speed_m_s": speed * math.pi * 0.446,
        "power_in_w": np.full(n, 250.0),
        "corr_v": speed / 1.8,
    }


def _window_error(duration_s: float, start_s: float) -> np.ndarray:
    return _known_error(round(duration_s * 1000))[round(start_s * 1000):]


def test_known_error_std_max_rms_and_window() -> None:
    m = winch_metrics(ArrayTrace(_trace(60.0)), VALUES, STATES, PLANT)
    e = _window_error(60.0, METRIC_START_S)
    assert m["track_err_std_rev"] == pytest.approx(e.std(), rel=1e-9)
    assert m["track_err_std_cm"] == pytest.approx(e.std() * CM_PER_REV, rel=1e-9)
    assert m["track_err_max_cm"] == pytest.approx(np.abs(e).max() * CM_PER_REV, rel=1e-12)
    assert m["track_err_rms_cm"] == pytest.approx(np.sqrt(np.mean(e**2)) * CM_PER_REV, rel=1e-9)
    assert m["metric_window_s"] == [10.0, 59.999]
    assert m["metric_ticks"] == 50_000
    assert m["sp_delay_ticks"] == 200
    # The sine's std is 0.02/sqrt(2) rev = 1.98 cm: the offset does not count, it does in RMS.
    assert m["track_err_std_cm"] == pytest.approx(0.02 / math.sqrt(2) * CM_PER_REV, rel=1e-3)


def test_the_set_point_delay_is_applied() -> None:
    tr = _trace(30.0, delay=200)
    tr["pos_rev"] = np.concatenate((np.zeros(200), tr["sp_rev"][:-200]))  # perfect tracking
    assert winch_metrics(ArrayTrace(tr), VALUES, STATES, PLANT)["track_err_std_rev"] == 0.0
    # The same run judged against an undelayed (or wrongly delayed) set point is 0.2 s late.
    for delay_ms in (0, 100):
        m = winch_metrics(ArrayTrace(tr), {**VALUES, "sp_delay_ms": delay_ms}, STATES, PLANT)
        assert m["track_err_std_rev"] > 0.01
    # Without sp_delay_ms the default 200 ms applies.
    m = winch_metrics(ArrayTrace(tr), {"drum_diameter_m": 0.446}, STATES, PLANT)
    assert m["track_err_std_rev"] == 0.0


def test_a_short_run_is_evaluated_after_its_first_quarter() -> None:
    m = winch_metrics(ArrayTrace(_trace(20.0, run_from_s=0.5)), VALUES, STATES, PLANT)
    assert m["metric_window_s"] == [5.0, 19.999]
    assert m["track_err_std_rev"] == pytest.approx(_window_error(20.0, 5.0).std(), rel=1e-9)


def test_only_run_ticks_count() -> None:
    tr = _trace(60.0)
    limp = slice(30_000, 35_000)
    tr["ecu_state"][limp] = STATES["LIMP"]
    tr["pos_rev"][limp] += 3.0  # what the motor does in LIMP is not tracking
    m = winch_metrics(ArrayTrace(tr), VALUES, STATES, PLANT)
    e = np.delete(_known_error(60_000), np.r_[limp])[10_000:]
    assert m["track_err_std_rev"] == pytest.approx(e.std(), rel=1e-9)
    assert m["metric_ticks"] == 45_000


def test_no_run_tick_gives_none() -> None:
    tr = _trace(20.0)
    tr["ecu_state"][:] = STATES["LIMP"]
    m = winch_metrics(ArrayTrace(tr), VALUES, STATES, PLANT)
    for k in ("track_err_std_rev", "track_err_std_cm", "track_err_max_cm", "track_err_rms_cm",
              "metric_window_s"):
        assert m[k] is None, k
    assert m["metric_ticks"] == 0
    assert m["max_speed_rps"] is not None


def test_cm_use_the_plant_drum() -> None:
    tr = ArrayTrace(_trace(30.0))
    m446 = winch_metrics(tr, VALUES, STATES, PLANT)
    m500 = winch_metrics(tr, VALUES, STATES, {"drum_diameter_m": 0.5})
    assert m500["track_err_std_rev"] == m446["track_err_std_rev"]
    assert m500["track_err_std_cm"] == pytest.approx(m446["track_err_std_cm"] * 0.5 / 0.446)
    m_cal = winch_metrics(tr, {**VALUES, "drum_diameter_m": 0.5}, STATES, None)  # no plant dict
    assert m_cal["track_err_std_cm"] == pytest.approx(m500["track_err_std_cm"])


def test_speed_and_power() -> None:
    tr = _trace(30.0)
    tr["speed_rps"][12_345] = -4.5
    tr["line_speed_m_s"][23_456] = 3.25
    tr["power_in_w"][:10_000] = 1000.0
    m = winch_metrics(ArrayTrace(tr), VALUES, STATES, PLANT)
    assert m["max_speed_rps"] == 4.5
    assert m["max_line_speed_m_s"] == 3.25
    assert m["energy_in_kj"] == pytest.approx((1000.0 * 10 + 250.0 * 20) / 1000.0)
    assert m["mean_power_in_w"] == pytest.approx(15_000.0 / 30.0)


def test_streamed_trace_file_gives_the_same_metrics(tmp_path: Path) -> None:
    tr = _trace(25.0)
    tw = TraceWriter(COLUMNS, directory=tmp_path / "parts", chunk=1000)
    for k in range(len(tr["t_ms"])):
        for c in COLUMNS:
            tw.buf[c][tw.i] = tr[c][k]
        tw.commit()
    tw.close(tmp_path / "trace.npz")
    streamed = winch_metrics(TraceReader(tmp_path / "trace.npz"), VALUES, STATES, PLANT)
    whole = winch_metrics(ArrayTrace(tr), VALUES, STATES, PLANT)
    assert streamed.keys() == whole.keys()
    assert whole["hysteresis_width_v"] is None and streamed["hysteresis_width_v"] is None
    for k, v in whole.items():
        assert streamed[k] == (None if v is None else pytest.approx(v, rel=1e-12)), k


def test_a_closed_loop_run_has_no_hysteresis_width() -> None:
    assert winch_metrics(ArrayTrace(_trace(30.0)), VALUES, STATES, PLANT)["hysteresis_width_v"] \
        is None


def test_paper_numbers() -> None:
    assert PAPER_PID_STD_CM == {"testcase": 2.11, "benchmark": 2.4}
    assert PAPER_MPC_STD_CM == {"testcase": 1.67, "benchmark": 1.66}


# ------------------------------------------------------------------------- hysteresis


def _play(x: np.ndarray, half_width_v: float) -> np.ndarray:
    """The play (backlash) operator of REFERENCE 3: y = min(max(y_prev, x - r), x + r)."""
    y = np.empty_like(x)
    prev = x[0]
    for i, xi in enumerate(x.tolist()):
        prev = min(max(prev, xi - half_width_v), xi + half_width_v)
        y[i] = prev
    return y


def _speed_of_spool(y: np.ndarray) -> np.ndarray:
    """The valve's dead band and a 1.8 rps/V slope on each side (SPEC)."""
    lo, hi = DEAD_BAND_V
    return np.where(y > hi, 1.8 * (y - hi), np.where(y < lo, 1.8 * (y - lo), 0.0))


def _lagged(x: np.ndarray, corner_rad_s: float = 24.0) -> np.ndarray:
    a = math.exp(-corner_rad_s * 1e-3)
    out = np.empty_like(x)
    s = x[0]
    for i, xi in enumerate(x.tolist()):
        s = xi + (s - xi) * a
        out[i] = s
    return out


def _triangle(rate_v_s: float, start_v: float = 5.745) -> np.ndarray:
    """A quasi-static ramp at 1 kHz: neutral -> 10 V -> 0 V -> neutral."""
    step = rate_v_s * 1e-3
    return np.concatenate((np.arange(start_v, 10.0, step), np.arange(10.0, 0.0, -step),
                           np.arange(0.0, start_v, step)))


@pytest.mark.parametrize("half_width_v", [0.0, 0.1, 0.25, 0.6])
def test_hysteresis_width_of_a_play_operator(half_width_v: float) -> None:
    v = _triangle(0.5)
    width = hysteresis_width_v(v, _speed_of_spool(_play(v, half_width_v)))
    assert width == pytest.approx(2 * half_width_v, abs=1e-6)


def test_hysteresis_width_over_several_cycles_and_falling_first() -> None:
    v = np.tile(_triangle(1.0), 3)
    assert hysteresis_width_v(v, _speed_of_spool(_play(v, 0.3))) == pytest.approx(0.6, abs=1e-6)
    v = v[::-1].copy()
    assert hysteresis_width_v(v, _speed_of_spool(_play(v, 0.3))) == pytest.approx(0.6, abs=1e-6)


def test_hysteresis_width_with_a_lagging_speed() -> None:
    """The speed loop's lag (24 rad/s) adds twice the ramp rate times 1/24 s."""
    v = _triangle(0.5)
    width = hysteresis_width_v(v, _lagged(_speed_of_spool(_play(v, 0.25))))
    assert width == pytest.approx(0.5 + 2 * 0.5 / 24.0, abs=0.005)


def test_dither_shrinks_the_apparent_width() -> None:
    """REFERENCE 3: a dither of amplitude a in front of a play of half-width r and a low-pass
    after it give an apparent width of about 2*max(r - a, 0)."""
    v = _triangle(0.1)
    dither = 0.1 * np.sin(2 * np.pi * 100.0 * np.arange(v.size) * 1e-3)
    width = hysteresis_width_v(v + dither, _lagged(_speed_of_spool(_play(v + dither, 0.25))))
    assert width == pytest.approx(2 * (0.25 - 0.1), abs=0.03)


def test_not_a_ramp_gives_none() -> None:
    n = 40_000
    t = np.arange(n) * 1e-3
    u = 0.5 * np.sin(2 * np.pi * 0.1 * t)
    closed_loop = np.where(u > 0, DEAD_BAND_V[1] + u, DEAD_BAND_V[0] + u)  # skips the dead band
    assert hysteresis_width_v(closed_loop, 1.8 * u) is None
    assert hysteresis_width_v(np.full(n, 6.0), np.zeros(n)) is None  # flat
    assert hysteresis_width_v(np.linspace(0, 10, 5), np.linspace(-3, 3, 5)) is None  # too short
    up = np.linspace(0.0, 10.0, n)
    assert hysteresis_width_v(up, _speed_of_spool(up)) is None  # rising only
    wobble = 5.745 + 4.0 * np.sin(2 * np.pi * 0.5 * t)  # 40 reversals: no ramp
    assert hysteresis_width_v(wobble, _speed_of_spool(wobble)) is None
    v = _triangle(1.0)
    s = _speed_of_spool(v)
    s[100] = np.nan
    assert hysteresis_width_v(v, s) is None


def test_hysteresis_width_refuses_mismatched_records() -> None:
    with pytest.raises(ValueError, match="equal length"):
        hysteresis_width_v(np.zeros(10), np.zeros(11))


def test_metrics_find_the_width_of_a_ramp_run() -> None:
    v = _triangle(0.5)
    speed = _lagged(_speed_of_spool(_play(v, 0.25)))
    n = v.size
    tr = {c: np.zeros(n) for c in COLUMNS}
    tr.update(t_ms=np.arange(n, dtype=np.float64), corr_v=v, speed_rps=speed,
              ecu_state=np.full(n, STATES["RUN"], dtype=np.float64))
    m = winch_metrics(ArrayTrace(tr), VALUES, STATES, PLANT)
    assert m["hysteresis_width_v"] == pytest.approx(0.5 + 2 * 0.5 / 24.0, abs=0.005)
