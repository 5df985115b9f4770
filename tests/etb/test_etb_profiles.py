"""Tests for hil.profiles: built-in setpoint profiles and CSV profile loading."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.etb.profiles import PROFILES, ProfileError, load_profile_csv, make_profile

SEEDED = ("random", "track")


@pytest.mark.parametrize("name", PROFILES)
@pytest.mark.parametrize("duration_s", [0.001, 0.25, 0.3, 1.0, 2.5004, 12.3456])
def test_length_dtype_and_range(name: str, duration_s: float) -> None:
    p = make_profile(name, duration_s, seed=3)
    assert p.dtype == np.float64
    assert p.shape == (round(duration_s * 1000),)
    assert np.all(np.isfinite(p))
    assert p.min() >= 0.0 and p.max() <= 100.0


@pytest.mark.parametrize("name", PROFILES)
def test_initial_hold(name: str) -> None:
    p = make_profile(name, 2.0, seed=1)
    hold = 50.0 if name in ("sine", "sweep") else 10.0
    np.testing.assert_array_equal(p[:300], hold)


@pytest.mark.parametrize("name", PROFILES)
def test_deterministic_per_seed(name: str) -> None:
    np.testing.assert_array_equal(make_profile(name, 5.0, seed=7), make_profile(name, 5.0, 7))


@pytest.mark.parametrize("name", SEEDED)
def test_seeds_differ(name: str) -> None:
    a, b = make_profile(name, 10.0, seed=0), make_profile(name, 10.0, seed=1)
    assert np.max(np.abs(a - b)) > 5.0


@pytest.mark.parametrize("name", SEEDED)
def test_seeded_prefix_stable(name: str) -> None:
    """A longer run of the same seed starts with the same samples (only sweep depends on
    the duration, through its chirp span)."""
    np.testing.assert_allclose(make_profile(name, 3.0, 5), make_profile(name, 8.0, 5)[:3000])


@settings(max_examples=40, deadline=None)
@given(
    name=st.sampled_from(PROFILES),
    duration_s=st.floats(0.001, 30.0),
    seed=st.integers(0, 2**31),
)
def test_every_profile_within_0_100(name: str, duration_s: float, seed: int) -> None:
    p = make_profile(name, duration_s, seed)
    assert p.shape == (round(duration_s * 1000),)
    assert np.all((p >= 0.0) & (p <= 100.0))


def test_step() -> None:
    p = make_profile("step", 1.0)
    np.testing.assert_array_equal(p[:300], 10.0)
    np.testing.assert_array_equal(p[300:], 80.0)


def test_staircase_levels() -> None:
    p = make_profile("staircase", 15.0)
    # Level at the middle of each 0.5 s stair after the 0.3 s hold.
    mids = p[300 + 250 :: 500]
    up = [20, 30, 40, 50, 60, 70, 80]
    down = [70, 60, 50, 40, 30, 20, 10]
    np.testing.assert_array_equal(mids[:14], up + down)
    np.testing.assert_array_equal(mids[14:28], up + down)
    assert set(np.unique(p)) == {10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0}
    assert np.max(np.abs(np.diff(p))) == 10.0
    # Steps happen exactly every 500 ms after the hold.
    changes = np.flatnonzero(np.diff(p)) + 1
    assert changes[0] == 300
    assert np.all(np.diff(changes) == 500)


def test_sine() -> None:
    p = make_profile("sine", 3.3)
    t = np.arange(3300) / 1000.0
    expected = np.where(t < 0.3, 50.0, 50.0 + 30.0 * np.sin(2 * np.pi * (t - 0.3)))
    np.testing.assert_allclose(p, expected, atol=1e-9)
    assert p[300] == pytest.approx(50.0)
    assert p[550] == pytest.approx(80.0)
    assert p[1050] == pytest.approx(20.0)


def _zero_crossing_rate_hz(x: np.ndarray) -> float:
    s = np.signbit(x - 50.0)
    return np.count_nonzero(s[1:] != s[:-1]) / 2.0 / (x.size / 1000.0)


def test_sweep_amplitude_and_chirp() -> None:
    p = make_profile("sweep", 20.3)
    body = p[300:]
    assert body.min() == pytest.approx(30.0, abs=0.05)
    assert body.max() == pytest.approx(70.0, abs=0.05)
    # Instantaneous frequency grows logarithmically from 0.2 Hz to 10 Hz over 20 s:
    # f(tau) = 0.2 * 50 ** (tau / 20).  The last second averages about 9.2 Hz.
    last_s = _zero_crossing_rate_hz(body[-1000:])
    f_mean_last = 0.2 * 20 / math.log(50) * (50**1.0 - 50 ** (19 / 20)) / 1.0
    assert last_s == pytest.approx(f_mean_last, abs=1.0)
    # Early on it is slow: fewer than 3 half-periods in the first 2 s.
    assert _zero_crossing_rate_hz(body[1:2000]) < 0.5


def test_random_levels() -> None:
    p = make_profile("random", 30.0, seed=11)
    body = p[300:]
    assert body.min() >= 10.0 and body.max() <= 85.0
    assert body[400:].min() >= 15.0 - 1e-9  # once away from the 10 % hold
    # Smoothed: per-tick change bounded by 70 % * (1 - exp(-1/20)).
    assert np.max(np.abs(np.diff(p))) <= 70.0 * (1 - math.exp(-1 / 20)) + 1e-9
    # Level changes every 0.2-0.6 s: 30 s gives roughly 50-150 levels; count plateaus
    # by looking for large filtered slopes.
    moving = np.abs(np.diff(body)) > 0.05
    onsets = np.count_nonzero(moving[1:] & ~moving[:-1])
    assert 40 <= onsets <= 150
    assert np.ptp(body) > 50.0


def test_track_looks_like_a_lap() -> None:
    p = make_profile("track", 60.0, seed=2)
    body = p[300:]
    assert body.min() >= 5.0 - 1e-9 and body.max() <= 100.0
    wot = np.mean(body >= 90.0)
    closed = np.mean(body <= 10.0)
    assert 0.3 < wot < 0.85  # mostly on straights
    assert 0.05 < closed < 0.4  # braking zones
    # Several braking events (WOT -> closed transitions).
    lifts = np.count_nonzero((body[1:] <= 10.0) & (body[:-1] > 10.0))
    assert lifts >= 8
    # Partial throttle exists (corner exits / maintenance throttle / blips).
    assert np.mean((body > 15.0) & (body < 85.0)) > 0.03


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("name", "duration_s", "seed"),
    [
        ("nope", 1.0, 0),
        ("step", 0.0, 0),
        ("step", -1.0, 0),
        ("step", float("nan"), 0),
        ("step", float("inf"), 0),
        ("random", 1.0, -1),
    ],
)
def test_make_profile_errors(name: str, duration_s: float, seed: int) -> None:
    with pytest.raises(ProfileError) as exc:
        make_profile(name, duration_s, seed)
    assert "\n" not in str(exc.value)


def test_unknown_profile_lists_choices() -> None:
    with pytest.raises(ProfileError, match="unknown profile 'nope'.*staircase"):
        make_profile("nope", 1.0)


def test_profile_error_is_value_error() -> None:
    assert issubclass(ProfileError, ValueError)


# --------------------------------------------------------------------------- CSV


def _write(tmp_path: Path, text: str, name: str = "prof.csv") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_csv_interpolation_hand_computed(tmp_path: Path) -> None:
    path = _write(tmp_path, "t_s,setpoint_pct\n0.002,20\n0.006,60\n0.007,10\n")
    p = load_profile_csv(path, 0.010)
    # t[ms]:     0   1   2   3   4   5   6   7   8   9
    expected = [20, 20, 20, 30, 40, 50, 60, 10, 10, 10]
    np.testing.assert_allclose(p, expected, atol=1e-9)
    assert p.dtype == np.float64


def test_csv_single_row_and_blank_lines(tmp_path: Path) -> None:
    path = _write(tmp_path, "t_s,setpoint_pct\n\n 1.5 , 42.5 \n\n")
    np.testing.assert_array_equal(load_profile_csv(path, 0.004), [42.5] * 4)


def test_csv_longer_than_duration_and_str_path(tmp_path: Path) -> None:
    path = _write(tmp_path, "t_s,setpoint_pct\n0,0\n1,100\n")
    p = load_profile_csv(str(path), 0.5)
    assert p.shape == (500,)
    np.testing.assert_allclose(p, np.arange(500) / 10.0, atol=1e-9)


def test_csv_crlf_and_bom(tmp_path: Path) -> None:
    path = tmp_path / "win.csv"
    path.write_bytes(b"\xef\xbb\xbft_s,setpoint_pct\r\n0,10\r\n0.002,30\r\n")
    np.testing.assert_allclose(load_profile_csv(path, 0.003), [10, 20, 30])


def test_csv_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.csv"
    with pytest.raises(ProfileError, match=r"absent\.csv: no such file"):
        load_profile_csv(path, 1.0)


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        ("", None, "empty file"),
        ("\n  \n", None, "empty file"),
        ("t_s,setpoint_pct\n", None, "no data rows"),
        ("time,setpoint\n0,10\n", 1, "header must be 't_s,setpoint_pct'"),
        ("t_s,setpoint_pct,extra\n0,10\n", 1, "header must be"),
        ("setpoint_pct,t_s\n0,10\n", 1, "header must be"),
        ("0,10\n1,20\n", 1, "header must be"),
        ("t_s,setpoint_pct\n0,10\n0.5,abc\n", 3, "setpoint_pct is not a number: 'abc'"),
        ("t_s,setpoint_pct\n0,10\nx,20\n", 3, "t_s is not a number: 'x'"),
        ("t_s,setpoint_pct\n0,10\n,20\n", 3, "t_s is not a number: ''"),
        ("t_s,setpoint_pct\n0,10\n1,20,30\n", 3, "expected 2 fields, got 3"),
        ("t_s,setpoint_pct\n0\n", 2, "expected 2 fields, got 1"),
        ("t_s,setpoint_pct\n0,10\n1,20\n1,30\n", 4, "time must increase strictly"),
        ("t_s,setpoint_pct\n0,10\n2,20\n1,30\n", 4, "got 1 after 2"),
        ("t_s,setpoint_pct\n0,10\nnan,20\n", 3, "t_s must be finite"),
        ("t_s,setpoint_pct\n0,10\n1,nan\n", 3, "setpoint_pct must be finite"),
        ("t_s,setpoint_pct\n0,inf\n", 2, "setpoint_pct must be finite"),
        ("t_s,setpoint_pct\n-inf,10\n", 2, "t_s must be finite"),
        ("t_s,setpoint_pct\n-0.1,10\n", 2, "time must be >= 0"),
        ("t_s,setpoint_pct\n0,10\n\n1,100.5\n", 4, "setpoint must be in [0, 100] %, got 100.5"),
        ("t_s,setpoint_pct\n0,-1\n", 2, "setpoint must be in [0, 100]"),
    ],
)
def test_csv_errors(tmp_path: Path, text: str, line: int | None, fragment: str) -> None:
    path = _write(tmp_path, text, "bad_profile.csv")
    with pytest.raises(ProfileError) as exc:
        load_profile_csv(path, 1.0)
    msg = str(exc.value)
    assert "\n" not in msg
    prefix = f"{path}:{line}: " if line is not None else f"{path}: "
    assert msg.startswith(prefix), msg
    assert "bad_profile.csv" in msg
    assert fragment in msg, msg


def test_csv_bad_duration(tmp_path: Path) -> None:
    path = _write(tmp_path, "t_s,setpoint_pct\n0,10\n")
    with pytest.raises(ProfileError, match="duration"):
        load_profile_csv(path, 0.0)
