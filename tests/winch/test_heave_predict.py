"""The heave prediction (issue 11 item 3): the sliced fixed-point FFT against numpy, its peak
estimator, the predictor on a known sea, its calibration checks, and its error metric."""

from __future__ import annotations

import math

import numpy as np
import pytest

from canlayer.params import CalibrationError
from firmware.common.blocks.fft import fft_load, fft_peaks, fft_stage, fft_state
from firmware.winch.calibration import _fft, build_calibration
from firmware.winch.predict import extrapolate_heave, predict_heave, predict_state, predict_update
from hil.winch.predict_metrics import predict_metrics
from hil.winch.profiles import TESTCASE_HZ, profile_setpoints
from plant_emulator.trace import ArrayTrace

MPC = {"winch_controller": "mpc"}


def _transform(x: list[int], log2n: int) -> np.ndarray:
    p = _fft(log2n)
    s = fft_state(p)
    fft_load(p, s, x)
    done = [fft_stage(p, s) for _ in range(log2n)]
    assert done == [False] * (log2n - 1) + [True]  # one stage per call, complete at the last
    assert fft_stage(p, s)  # and a call after that changes nothing
    return np.array(s.re) + 1j * np.array(s.im)


@pytest.mark.parametrize("log2n", [4, 6, 8])
def test_the_sliced_fixed_point_fft_matches_numpy(log2n: int) -> None:
    rng = np.random.default_rng(log2n)
    x = rng.integers(-(1 << 15), 1 << 15, 1 << log2n)
    got = _transform([int(v) for v in x], log2n)
    want = np.fft.fft(x)
    # each stage rounds its twiddle products to 1/2 LSB and the Q14 twiddles are within
    # 2^-15: well under a few LSB per stage of the grown signal's scale
    assert np.max(np.abs(got - want)) <= 2.0 ** (15 - 14) * (1 << log2n) * log2n
    assert np.max(np.abs(got - want)) / np.max(np.abs(want)) < 1e-3


@pytest.mark.parametrize("cycles", [6.4, 10.25, 3.5, 7.0])
def test_peaks_are_refined_to_a_twentieth_of_a_bin(cycles: float) -> None:
    """A parabola through the magnitudes would put 6.4 near 6.2 on this rectangular window;
    Jacobsen's estimator is within 0.05 bin."""
    n = 64
    x = [round(4000 * math.cos(2 * math.pi * cycles * i / n + 0.3)) for i in range(n)]
    p = _fft(6)
    s = fft_state(p)
    fft_load(p, s, x)
    while not fft_stage(p, s):
        pass
    (peak,) = fft_peaks(p, s, 1, 6, 1)
    assert abs(peak / 256 - cycles) < 0.05


def _predictor_on(profile: str, seconds: float):
    """The predictor fed every 100 ms; from 60 s on (the 51.2 s window full) the heave 300 ms
    after each sample predicted from it and its slope, with the modes and without (the
    linear extrapolation)."""
    cal = build_calibration(MPC)
    p = cal.predict
    s = predict_state(p)
    h = profile_setpoints(profile, seconds + 1.0)
    q11 = [round(h[k] * 2048) for k in range(round(seconds * 1000))]
    err, lin = [], []
    for k in range(0, round(seconds * 1000), 100):
        predict_update(p, s, q11[k], 0)
        if k >= 60_000:
            slope = q11[k] - q11[k - 100]
            err.append(predict_heave(p, s, 300, 0, q11[k], slope) / 2048 - h[k + 300])
            lin.append(extrapolate_heave(300, 0, q11[k], slope) / 2048 - h[k + 300])
    return s, np.array(err), np.array(lin)


def test_the_predictor_finds_the_test_case_modes_and_predicts_300_ms_within_a_cm() -> None:
    s, err, lin = _predictor_on("testcase", 80.0)
    hz = sorted(i * 1000 / 2**31 for i in s.inc)
    assert np.allclose(hz, TESTCASE_HZ, atol=0.003), hz
    assert s.transforms > 50
    rms = np.sqrt(np.mean(err**2))
    assert rms < 0.01  # m; holding the sample: about 9 cm
    assert rms < 0.5 * np.sqrt(np.mean(lin**2))  # the modes' curvature halves the linear's


def test_the_prediction_buffer_must_cover_the_horizon() -> None:
    with pytest.raises(CalibrationError, match="predict_buffer_ms"):
        build_calibration({**MPC, "mpc_np_steps": 80})
    build_calibration({**MPC, "mpc_np_steps": 80, "predict_buffer_ms": 750})
    build_calibration({**MPC, "mpc_np_steps": 80, "predict_enable": 0})  # no predictor
    with pytest.raises(CalibrationError, match="power of two"):
        build_calibration({**MPC, "predict_fft_points": 48})
    with pytest.raises(CalibrationError, match="multiple of 100"):
        build_calibration({**MPC, "predict_fft_spacing_ms": 250})
    with pytest.raises(CalibrationError, match="longer than the window"):
        build_calibration({**MPC, "predict_min_window_s": 100.0})


@pytest.mark.parametrize(("sets", "needle"), [
    ({"u_max_v": 5.0}, "beyond the gain correction's table"),
    ({"u_max_v": 5.0, "gain_correction_enable": 0}, "-0.63 .. 12.12 V at the valve"),
    ({"valve_max_v": 9.0}, "2.26 .. 9.23 V at the valve"),
])
def test_mpc_bounds_the_valve_cannot_deliver_are_refused_when_built(sets, needle) -> None:
    """The MPC's voltage bound through the gain and dead-band corrections must stay within
    the valve's limits (else its planned moves are clipped unseen); the PID is not checked."""
    with pytest.raises(CalibrationError, match=needle.replace(".", r"\.")):
        build_calibration({**MPC, **sets})
    build_calibration(sets)  # the PID


def test_the_prediction_error_is_measured_against_the_heave_that_came() -> None:
    """Frames every 100 ms predicting heave(k + H) + a known error, in chunks smaller than the
    horizon's wait (predictions carried to the next chunk)."""
    n = 5000
    k = np.arange(n)
    heave = np.sin(k / 300.0)
    rx = (k % 100 == 0).astype(float)
    mid_err, end_err = 0.01, -0.02
    shifted = lambda h: np.sin(np.minimum(k + h, n - 1) / 300.0)  # noqa: E731
    tr = ArrayTrace({"heave_m": heave, "pred_rx": rx, "pred_mid_m": shifted(200) + mid_err,
                     "pred_end_m": shifted(300) + end_err})
    values = {"mpc_np_steps": 50, "sp_delay_ms": 200}
    got = predict_metrics(tr, values, 1000, 2.0)
    assert got["predict_mid_ms"] == 200 and got["predict_end_ms"] == 300
    assert got["predict_samples"] == len([t for t in range(1000, n - 300, 100)])
    assert got["predict_err_mid_rms_cm"] == pytest.approx(1.0)
    assert got["predict_err_end_rms_cm"] == pytest.approx(2.0)
    assert got["predict_err_mid_mean_abs_rev"] == pytest.approx(0.02)
    hold = heave[1000:n - 300:100] - heave[1300::100][:got["predict_samples"]]
    assert got["predict_hold_end_rms_cm"] == pytest.approx(100 * np.sqrt(np.mean(hold**2)))
    # read in chunks shorter than the wait: the same
    small = predict_metrics(_Chunked(tr, 128), values, 1000, 2.0)
    assert small == pytest.approx(got)
    none = predict_metrics(ArrayTrace({"heave_m": heave}), values, 0, 2.0)
    assert none["predict_err_end_rms_cm"] is None and none["predict_samples"] == 0


class _Chunked(ArrayTrace):
    def __init__(self, tr: ArrayTrace, rows: int) -> None:
        super().__init__(tr._arrays)
        self._chunk = rows

    def chunks(self, columns, rows=0):
        return super().chunks(columns, rows=self._chunk)
