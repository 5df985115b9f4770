"""Tests for hil.winch.profiles: the heave references (m per 1 ms tick) and CSV records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from canlayer.dbc import dbc_path, load_database
from hil.winch import profiles as wp
from hil.winch.profiles import (
    CSV_HEADER,
    PROFILES,
    ProfileError,
    benchmark_waves,
    csv_setpoints,
    make_profile,
    profile_setpoints,
)

WAVES = ("testcase", "benchmark", "jonswap", "sine")


def _spectrum(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum [m] and its frequencies [Hz] of a 1 kHz record."""
    amp = 2.0 * np.abs(np.fft.rfft(x)) / x.size
    return np.fft.rfftfreq(x.size, d=1e-3), amp


# ----------------------------------------------------------------------------- all profiles


@pytest.mark.parametrize("name", PROFILES)
@pytest.mark.parametrize("duration_s", [0.001, 0.25, 7.3456])
def test_length_dtype_finite(name: str, duration_s: float) -> None:
    p = make_profile(name, duration_s, seed=3)
    assert p.dtype == np.float64
    assert p.shape == (round(duration_s * 1000),)
    assert np.isfinite(p).all()


@pytest.mark.parametrize("name", WAVES)
def test_waves_start_at_zero_and_ramp_in_smoothly(name: str) -> None:
    p = make_profile(name, 20.0, seed=1)
    assert p[0] == 0.0
    # The cosine taper has zero slope at t = 0: the first tick moves less than a micrometre,
    # the first 100 ms less than a millimetre (the taper is 0.001 there).
    assert abs(p[1]) < 1e-6
    assert np.max(np.abs(p[:100])) < 1e-3
    # No jump anywhere: a tick moves at most 2 mm (2 m/s), and the slope changes smoothly.
    assert np.max(np.abs(np.diff(p))) < 2e-3
    assert np.max(np.abs(np.diff(p, 2))) < 1e-5
    # By the end of the taper the record is moving at full size.
    assert np.max(np.abs(p[5000:])) > 0.3


def test_step_holds_zero_then_steps_half_a_metre_at_5_s() -> None:
    p = make_profile("step", 8.0)
    np.testing.assert_array_equal(p[:5000], 0.0)
    np.testing.assert_array_equal(p[5000:], 0.5)


def test_sine_is_one_metre_at_a_tenth_of_a_hertz_after_the_taper() -> None:
    p = make_profile("sine", 40.0)
    t = np.arange(40_000) * 1e-3
    after = t >= 5.0
    np.testing.assert_allclose(p[after], np.sin(2 * np.pi * 0.1 * t[after]), atol=1e-12)
    assert np.max(np.abs(p)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name", PROFILES)
def test_chunked_access_matches_whole_array(name: str) -> None:
    sp = profile_setpoints(name, 20.0, seed=2)
    whole = sp.array()
    assert len(sp) == 20_000
    for k in (0, 1, 8191, 8192, 12345, 19_999, 3):
        assert sp[k] == whole[k]
    with pytest.raises(IndexError):
        sp[20_000]


@pytest.mark.parametrize("name", PROFILES)
def test_longer_run_starts_with_the_same_samples(name: str) -> None:
    np.testing.assert_array_equal(make_profile(name, 3.0, 5), make_profile(name, 9.0, 5)[:3000])


# ----------------------------------------------------------------------------- testcase


def test_testcase_has_exactly_three_modes_at_the_documented_frequencies() -> None:
    # 200 s after the taper: every mode has a whole number of periods (bins of 0.005 Hz).
    x = make_profile("testcase", 210.0)[10_000:]
    f, amp = _spectrum(x)
    peaks = [i for i in range(1, amp.size - 1)
             if amp[i] > amp[i - 1] and amp[i] >= amp[i + 1] and amp[i] > 0.01 * amp.max()]
    assert f[peaks] == pytest.approx(list(wp.TESTCASE_HZ))
    assert amp[peaks] == pytest.approx(list(wp.TESTCASE_AMP_M), rel=1e-6)


def test_testcase_heave_velocity_is_realistic() -> None:
    v = np.diff(make_profile("testcase", 200.0)) * 1000.0  # m/s
    assert 0.5 < np.max(np.abs(v)) < 0.8


# ----------------------------------------------------------------------------- benchmark


def test_benchmark_is_one_record_whatever_the_seed() -> None:
    a = make_profile("benchmark", 60.0, seed=0)
    np.testing.assert_array_equal(a, make_profile("benchmark", 60.0, seed=1))
    np.testing.assert_array_equal(a, make_profile("benchmark", 60.0, seed=987654))


def test_benchmark_is_a_narrow_band_sea_of_the_documented_state() -> None:
    w = benchmark_waves()
    assert w.freq_hz.size == 30
    assert 4.0 * w.std_m == pytest.approx(wp.BENCHMARK_HS_M)
    lo, hi = wp.BENCHMARK_BAND
    assert w.freq_hz.min() >= lo / wp.BENCHMARK_TP_S and w.freq_hz.max() <= hi / wp.BENCHMARK_TP_S
    # The largest components sit at the spectral peak, 1/Tp.
    top = w.freq_hz[np.argsort(w.amp_m)[-3:]]
    assert np.all(np.abs(top - 1.0 / wp.BENCHMARK_TP_S) < 0.02)
    v = np.diff(make_profile("benchmark", 100.0)) * 1000.0
    assert np.max(np.abs(v)) < 1.0  # m/s


# ----------------------------------------------------------------------------- jonswap


def test_jonswap_differs_by_seed() -> None:
    a, b = make_profile("jonswap", 60.0, seed=0), make_profile("jonswap", 60.0, seed=1)
    assert np.max(np.abs(a - b)) > 0.5
    np.testing.assert_array_equal(a, make_profile("jonswap", 60.0, seed=0))


@pytest.mark.parametrize(("hs_m", "seed"), [(None, 0), (None, 7), (3.5, 2)])
def test_jonswap_significant_height_is_four_std(hs_m: float | None, seed: int) -> None:
    x = make_profile("jonswap", 1210.0, seed=seed, hs_m=hs_m)[10_000:]
    assert 4.0 * x.std() == pytest.approx(2.0 if hs_m is None else hs_m, rel=0.04)


def _peak_hz(x: np.ndarray) -> float:
    """The frequency of the largest smoothed spectral density (0.02 Hz running mean)."""
    f, amp = _spectrum(x)
    width = max(1, round(0.02 / f[1]))
    density = np.convolve(amp**2, np.ones(width) / width, mode="same")
    return float(f[np.argmax(density)])


@pytest.mark.parametrize("tp_s", [6.0, 9.0, 14.0])
def test_jonswap_tp_moves_the_spectral_peak(tp_s: float) -> None:
    x = make_profile("jonswap", 1210.0, seed=4, tp_s=tp_s)[10_000:]
    assert _peak_hz(x) == pytest.approx(1.0 / tp_s, rel=0.12)


def test_jonswap_of_the_largest_sea_stays_in_the_heave_signal_range() -> None:
    p = make_profile("jonswap", 300.0, seed=1, hs_m=16.0, tp_s=20.0)
    assert p.min() >= -16.0 and p.max() <= 16.0 - 2**-11


def test_heave_range_is_the_dbc_signal_range() -> None:
    db = load_database(dbc_path("winch.dbc"))
    sig = db.get_message_by_name("WINCH_HEAVE").get_signal_by_name("HeavePosition")
    assert (sig.minimum, sig.maximum) == (wp.HEAVE_MIN_M, wp.HEAVE_MAX_M)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"name": "nope"}, "unknown profile 'nope'"),
        ({"duration_s": 0.0}, "duration"),
        ({"duration_s": float("nan")}, "duration"),
        ({"seed": -1}, "seed"),
        ({"hs_m": 0.0}, "hs must be in (0, 16] m"),
        ({"hs_m": -1.0}, "hs must be in"),
        ({"hs_m": 16.5}, "hs must be in"),
        ({"hs_m": float("nan")}, "hs must be in"),
        ({"hs_m": "big"}, "hs must be a number"),
        ({"tp_s": 1.0}, "tp must be in (1, 30] s"),
        ({"tp_s": 30.5}, "tp must be in"),
        ({"tp_s": float("inf")}, "tp must be in"),
        ({"name": "testcase", "hs_m": 2.0}, "profile 'testcase' takes none"),
        ({"name": "sine", "tp_s": 9.0}, "takes none"),
    ],
)
def test_bad_requests_are_one_line_profile_errors(kwargs: dict, fragment: str) -> None:
    args = {"name": "jonswap", "duration_s": 1.0, "seed": 0, **kwargs}
    with pytest.raises(ProfileError) as exc:
        profile_setpoints(**args)
    assert "\n" not in str(exc.value)
    assert fragment in str(exc.value), str(exc.value)


def test_unknown_profile_lists_choices() -> None:
    with pytest.raises(ProfileError, match="choose from testcase, benchmark, jonswap"):
        make_profile("nope", 1.0)


# ----------------------------------------------------------------------------- CSV


def _write(tmp_path: Path, text: str, name: str = "heave.csv") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_csv_interpolates_to_ticks_and_holds_after_the_end(tmp_path: Path) -> None:
    path = _write(tmp_path, f"{CSV_HEADER}\n0,0\n0.004,0.4\n0.006,-0.2\n")
    p = csv_setpoints(path, 0.010).array()
    expected = [0.0, 0.1, 0.2, 0.3, 0.4, 0.1, -0.2, -0.2, -0.2, -0.2]
    np.testing.assert_allclose(p, expected, atol=1e-12)
    assert p.dtype == np.float64


def test_csv_blank_lines_spaces_crlf_and_bom(tmp_path: Path) -> None:
    path = tmp_path / "win.csv"
    path.write_bytes(b"\xef\xbb\xbft_s, heave_m\r\n\r\n 0 , 1.5 \r\n0.002,2.5\r\n")
    np.testing.assert_allclose(csv_setpoints(str(path), 0.003).array(), [1.5, 2.0, 2.5])


def test_csv_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match=r"absent\.csv: no such file$"):
        csv_setpoints(tmp_path / "absent.csv", 1.0)


def test_csv_directory(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="is a directory"):
        csv_setpoints(tmp_path, 1.0)


def test_csv_too_large(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _write(tmp_path, f"{CSV_HEADER}\n" + "".join(f"{i},0\n" for i in range(100)))
    monkeypatch.setattr(wp, "CSV_MAX_BYTES", 64)
    with pytest.raises(ProfileError) as exc:
        csv_setpoints(path, 1.0)
    assert "more than the 64 allowed" in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        ("", None, "empty file"),
        (f"{CSV_HEADER}\n", None, "no data rows"),
        ("t_s,setpoint_pct\n0,10\n", 1, "header must be 't_s,heave_m'"),
        ("heave_m,t_s\n0,0\n", 1, "header must be"),
        ("0,0\n1,1\n", 1, "header must be"),
        (f"{CSV_HEADER}\n0,0\n0.5,abc\n", 3, "heave_m is not a number: 'abc'"),
        (f"{CSV_HEADER}\n0,0\nx,1\n", 3, "t_s is not a number: 'x'"),
        (f"{CSV_HEADER}\n0,0\n1_0,1\n", 3, "t_s is not a number: '1_0'"),
        (f"{CSV_HEADER}\n0,0\n1,2,3\n", 3, "expected 2 fields, got 3"),
        (f"{CSV_HEADER}\n0,0\n1,nan\n", 3, "heave_m must be finite"),
        (f"{CSV_HEADER}\n0,0\nnan,1\n", 3, "t_s must be finite"),
        (f"{CSV_HEADER}\n0,inf\n", 2, "heave_m must be finite"),
        (f"{CSV_HEADER}\n0.5,0\n", 2, "the first time must be 0, got 0.5"),
        (f"{CSV_HEADER}\n-1,0\n", 2, "the first time must be 0"),
        (f"{CSV_HEADER}\n0,0\n1,1\n1,2\n", 4, "time must increase strictly, got 1 after 1"),
        (f"{CSV_HEADER}\n0,0\n2,1\n1,2\n", 4, "got 1 after 2"),
        (f"{CSV_HEADER}\n0,0\n\n1,16.5\n", 4, "heave must be in [-16, 15.9995] m"),
        (f"{CSV_HEADER}\n0,-16.01\n", 2, "got -16.01"),
    ],
)
def test_csv_errors_are_one_clear_line(tmp_path: Path, text: str, line: int | None,
                                       fragment: str) -> None:
    path = _write(tmp_path, text, "bad_heave.csv")
    with pytest.raises(ProfileError) as exc:
        csv_setpoints(path, 1.0)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}:{line}: " if line is not None else f"{path}: "), msg
    assert fragment in msg, msg


def test_csv_bad_duration(tmp_path: Path) -> None:
    path = _write(tmp_path, f"{CSV_HEADER}\n0,0\n")
    with pytest.raises(ProfileError, match="duration"):
        csv_setpoints(path, 0.0)
