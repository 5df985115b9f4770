"""Tests for hil.etb.plot on synthetic traces: short runs drawn tick by tick, long ones from
min/max envelopes in bounded memory."""

from __future__ import annotations

import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from clihelp import REPO

from hil.etb.plot import TRACE_KEYS, decimated, plot_run, state_spans
from hil.etb.profiles import make_profile
from hil.plotting import ENVELOPE_BINS, MAX_POINTS, bin_rows_for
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
        "fc_est_a": 0.74 * (1 - np.exp(-t_ms / 800.0)),  # estimates converging from zero
        "ic_est_a": 1.03 * (1 - np.exp(-t_ms / 1200.0)),
        "fc_true_a": np.full(n, 0.74),
        "preload_true_a": np.full(n, 1.03),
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


def _long_trace(duration_s: float) -> dict[str, np.ndarray]:
    """The synthetic trace repeated every 10 s (cheap to make), with a one-tick current spike
    beyond anything else at 50 s and a 3 ms LIMP at 80 s."""
    base = synthetic_trace(10.0)
    reps = round(duration_s / 10.0)
    tr = {k: np.tile(v, reps) for k, v in base.items()}
    tr["t_ms"] = np.arange(len(tr["t_ms"]), dtype=np.float64)
    tr["i_motor_a"][50_000] = 9.0
    tr["ecu_state"][80_000:80_003] = ECU_LIMP
    return tr


def test_a_long_run_is_drawn_from_min_max_envelopes(tmp_path: Path) -> None:
    tr = _long_trace(100.0)
    d = decimated(ArrayTrace(tr), ECU_LIMP)
    assert d.bin_rows == bin_rows_for(100_000) > 1
    for k, (t_s, y) in d.lines.items():
        assert len(y) <= 2 * ENVELOPE_BINS <= MAX_POINTS
        ticks = np.rint(t_s * 1000).astype(int)
        np.testing.assert_array_equal(y, tr[k][ticks])  # every point drawn is a real sample
        assert np.all(np.diff(ticks) >= 0)  # in time order (a flat bin: twice the same)
        assert (y.min(), y.max()) == (tr[k].min(), tr[k].max())  # no peak lost
    assert d.lines["i_motor_a"][1].max() == 9.0
    assert any(a <= 80.0 < b for a, b in d.limp_spans)  # the 3 ms LIMP still shows
    assert any(a <= 3.5 and b >= 4.5 for a, b in d.limp_spans)
    assert d.t_ends_s == (0.0, 99.999)
    plot_run(ArrayTrace(tr), tmp_path / "long.png", "long", STATES)
    assert _png_size(tmp_path / "long.png") == (1600, 1000)


def test_a_long_run_is_decimated_holding_one_chunk() -> None:
    """What the decimation allocates for a 400 s trace (3.2 MB a column, 11 columns) stays near
    its output (10 lines of 6 400 points, 2.6 MB), not the columns."""
    tr = ArrayTrace(_long_trace(400.0))
    tracemalloc.start()
    try:
        decimated(tr, ECU_LIMP)
        _, peak_b = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak_b < 3.4e6, peak_b


_PLOT_RSS = """
import resource, sys
import numpy as np
from hil.etb.plot import plot_run
from plant_emulator.trace import ArrayTrace
states = {"INIT": 0, "RUN": 1, "LIMP": 2}
k = np.arange(400_000)
wild = np.where((k // 7) % 2, 100.0, 0.0)
tr = {c: wild for c in ("setpoint_pct", "pos_pct", "tps1_pct", "tps2_pct")}
tr |= {c: wild / 50 for c in ("fc_est_a", "ic_est_a", "fc_true_a", "preload_true_a")}
tr |= {"t_ms": k.astype(float), "i_motor_a": wild / 10 - 5, "duty": wild / 50 - 1,
       "ecu_state": np.ones(k.size)}
plot_run(ArrayTrace({c: v[:1] for c, v in tr.items()}), sys.argv[1] + "/warm.png", "w", states)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
plot_run(ArrayTrace(tr), sys.argv[1] + "/wild.png", "wild", states)
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024.0)
"""


def test_drawing_a_wild_long_run_takes_bounded_memory(tmp_path: Path) -> None:
    """Every bin of this trace spans its whole panel: drawn as one zigzag path, Agg would hold
    ~110 MB of cells for it; stroked in pieces it takes what a short run's plot takes (~10)."""
    r = subprocess.run([sys.executable, "-c", _PLOT_RSS, str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert float(r.stdout.split()[-1]) < 30.0
