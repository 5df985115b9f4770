"""Tests for hil.plot on a synthetic trace."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from hil.etb.plot import TRACE_KEYS, plot_run, state_spans
from hil.etb.profiles import make_profile
from plant_emulator.trace import ArrayTrace

STATES = {"INIT": 0, "RUN": 1, "LIMP": 2}
ECU_LIMP = STATES["LIMP"]


def synthetic_trace(duration_s: float = 6.0, seed: int = 1) -> dict[str, np.ndarray]:
    """A plausible run: first-order tracking of the track profile, noisy TPS, a LIMP
    period from 3.5 s to 4.5 s with the plate at 8 % limp-home and the motor off."""
    sp = make_profile("track", duration_s, seed)
    n = sp.size
    t_ms = np.arange(n, dtype=np.float64)
    rng = np.random.default_rng(seed)
    state = np.ones(n, dtype=np.int8)
    state[:50] = 0
    limp = (t_ms >= 3500) & (t_ms < 4500)
    state[limp] = ECU_LIMP
    pos = np.empty(n)
    pos[0] = 8.0
    a = 1 - np.exp(-1 / 15.0)
    for k in range(1, n):
        target = 8.0 if state[k] != 1 else sp[k]
        pos[k] = pos[k - 1] + a * (target - pos[k - 1])
    duty = np.clip(np.gradient(pos) * 2.0 + (pos - 8.0) * 0.01, -1, 1)
    duty[state != 1] = 0.0
    i_motor = duty * 6.0 + rng.normal(0, 0.05, n)
    return {
        "t_ms": t_ms,
        "setpoint_pct": sp,
        "pos_pct": pos,
        "tps1_pct": pos + rng.normal(0, 0.3, n),
        "tps2_pct": pos + 0.5 + rng.normal(0, 0.3, n),
        "i_motor_a": i_motor,
        "duty": duty,
        "ecu_state": state,
    }


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plot_run_writes_png(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "run.png"
    plot_run(ArrayTrace(synthetic_trace()), out, "track seed 1: synthetic", STATES)
    assert out.is_file()
    assert out.stat().st_size > 20_000
    assert _png_size(out) == (1600, 1000)


def test_plot_run_without_limp_and_tiny_trace(tmp_path: Path) -> None:
    tr = synthetic_trace(1.0)
    tr["ecu_state"] = np.ones_like(tr["ecu_state"])
    plot_run(ArrayTrace(tr), tmp_path / "nolimp.png", "no limp", STATES)
    assert (tmp_path / "nolimp.png").stat().st_size > 20_000
    tiny = {k: v[:1] for k, v in tr.items()}
    plot_run(ArrayTrace(tiny), tmp_path / "tiny.png", "one tick", STATES)
    assert _png_size(tmp_path / "tiny.png") == (1600, 1000)


def test_plot_run_rejects_bad_trace(tmp_path: Path) -> None:
    tr = synthetic_trace(1.0)
    del tr["duty"]
    with pytest.raises(ValueError, match="duty"):
        plot_run(ArrayTrace(tr), tmp_path / "x.png", "x", STATES)
    tr = synthetic_trace(1.0)
    tr["i_motor_a"] = tr["i_motor_a"][:-1]
    with pytest.raises(ValueError, match="i_motor_a"):
        plot_run(ArrayTrace(tr), tmp_path / "x.png", "x", STATES)
    assert not (tmp_path / "x.png").exists()


def test_state_spans() -> None:
    t = np.arange(10) / 1000.0
    st = np.array([0, 1, 2, 2, 1, 1, 2, 2, 2, 2])
    spans = state_spans(t, st, 2)
    np.testing.assert_allclose(spans, [(0.002, 0.004), (0.006, 0.010)])
    assert state_spans(t, st, 5) == []


def test_trace_keys() -> None:
    assert set(TRACE_KEYS) == set(synthetic_trace(0.5))
