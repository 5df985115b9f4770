"""Tests for hil.winch.plot on synthetic traces (short runs tick by tick, long ones enveloped)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from hil.plotting import MAX_POINTS
from hil.winch.plot import TRACE_KEYS, decimated, plot_run
from hil.winch.profiles import make_profile
from plant_emulator.trace import ArrayTrace

STATES = {"INIT": 0, "RUN": 1, "LIMP": 2}


def _trace(duration_s: float) -> dict[str, np.ndarray]:
    """The testcase heave followed 200 ms late with a small error; INIT for 1 s, LIMP from
    60 % to 70 % of the run."""
    n = round(duration_s * 1000)
    sp = make_profile("testcase", duration_s) / (math.pi * 0.446)
    ref = np.concatenate((np.zeros(200), sp[:-200]))[:n]
    t_s = np.arange(n) * 1e-3
    pos = ref - 0.015 * np.sin(2 * np.pi * 0.2 * t_s)
    state = np.full(n, 1.0)
    state[:1000] = 0.0
    state[round(0.6 * n):round(0.7 * n)] = 2.0
    speed = np.diff(pos, prepend=0.0) * 1000.0
    valve = np.where(state == 1, np.where(speed > 0, 7.12, 4.37) + speed / 1.8, 5.745)
    return {"t_ms": t_s * 1000.0, "sp_rev": sp, "pos_rev": pos, "valve_v": valve,
            "ecu_state": state}


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


@pytest.mark.parametrize("duration_s", [0.001, 15.0, 120.0])
def test_plot_run_writes_png(tmp_path: Path, duration_s: float) -> None:
    out = tmp_path / "sub" / "plot.png"
    plot_run(ArrayTrace(_trace(duration_s)), out, f"testcase {duration_s} s", STATES)
    assert _png_size(out) == (1600, 1000)


def test_reference_is_the_delayed_set_point_and_long_runs_are_enveloped() -> None:
    tr = _trace(120.0)
    d = decimated(ArrayTrace(tr), STATES, 200)
    assert d.bin_rows > 1
    t_s, ref = d.lines["ref_rev"]
    assert len(ref) <= 2 * (120_000 // d.bin_rows + 1) and len(ref) < 2 * MAX_POINTS
    k = np.rint(t_s * 1000).astype(int)
    valid = k >= 200
    np.testing.assert_array_equal(ref[valid], tr["sp_rev"][k[valid] - 200])
    _, err = d.lines["err_rev"]
    assert np.nanmax(np.abs(err)) == pytest.approx(0.015, rel=1e-3)  # the known error's peak
    states = {s for s, _, _ in d.shaded}
    assert states == {"INIT", "LIMP"}
    limp = [(a, b) for s, a, b in d.shaded if s == "LIMP"]
    assert limp[0][0] == pytest.approx(72.0, abs=0.2) and limp[0][1] == pytest.approx(84.0,
                                                                                      abs=0.2)


def test_missing_column(tmp_path: Path) -> None:
    tr = _trace(1.0)
    del tr["valve_v"]
    with pytest.raises(ValueError, match="valve_v"):
        plot_run(ArrayTrace(tr), tmp_path / "x.png", "x", STATES)
    assert "valve_v" in TRACE_KEYS
