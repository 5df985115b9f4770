"""Long runs in constant memory: the streamed bus-load meter and the chunked trace writer give
exactly what their whole-array counterparts give."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canlayer.busload import BusLoadMeter, bus_load_from_frames
from plant_emulator.trace import TraceWriter

# Frame times as a sorted sequence of gaps (a frame log is in time order).
_gaps = st.lists(st.floats(0.0, 0.7, allow_nan=False), min_size=0, max_size=400)
_dlc = st.integers(0, 8)


@settings(max_examples=200, deadline=None)
@given(gaps=_gaps, data=st.data(), window_s=st.sampled_from([0.05, 0.25, 1.0]))
def test_meter_equals_whole_capture(gaps, data, window_s):
    ts = list(np.cumsum([0.123] + gaps)) if gaps else []
    dlcs = data.draw(st.lists(_dlc, min_size=len(ts), max_size=len(ts)))
    meter = BusLoadMeter(window_s=window_s)
    for t, d in zip(ts, dlcs, strict=True):
        meter.add(t, d)
    assert meter.result() == bus_load_from_frames(ts, dlcs, window_s=window_s)


def test_meter_on_a_1khz_schedule_fills_whole_windows():
    meter = BusLoadMeter()
    for k in range(3000):
        meter.add(k * 0.001, 8)
    r = meter.result()
    assert r["n_windows"] == 3
    assert r["windows_pct"][0] == pytest.approx(r["windows_pct"][2])
    assert r["n_frames"] == 3000


def _fill(tw: TraceWriter, rows: int) -> None:
    for i in range(rows):
        for j, c in enumerate(tw.columns):
            tw.buf[c][tw.i] = i * 10.0 + j + 0.25
        tw.commit()


@pytest.mark.parametrize("rows", [0, 1, 6, 7, 13, 50])
def test_streamed_trace_equals_in_memory(tmp_path, rows):
    cols = ("t_s", "angle_deg", "i_a")
    held = TraceWriter(cols, chunk=7)
    streamed = TraceWriter(cols, directory=tmp_path / "parts", chunk=7)
    _fill(held, rows)
    _fill(streamed, rows)
    held.close(tmp_path / "held.npz")
    streamed.close(tmp_path / "streamed.npz")
    assert not (tmp_path / "parts").exists(), "the chunk files are removed once packed"
    with np.load(tmp_path / "held.npz") as a, np.load(tmp_path / "streamed.npz") as b:
        assert sorted(a.files) == sorted(b.files) == sorted(cols)
        for c in cols:
            assert b[c].dtype == np.float64 and b[c].shape == (rows,)
            np.testing.assert_array_equal(a[c], b[c])
    if rows:
        with np.load(tmp_path / "streamed.npz") as b:
            assert b["i_a"][rows - 1] == (rows - 1) * 10.0 + 2 + 0.25


def test_streamed_trace_holds_one_chunk(tmp_path):
    tw = TraceWriter(("x",), directory=tmp_path / "parts", chunk=16)
    _fill(tw, 1000)
    assert tw.buf["x"].shape == (16,) and not tw._held
    with pytest.raises(ValueError):
        tw.arrays()
