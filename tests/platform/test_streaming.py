"""Long runs in constant memory: the streamed bus-load meter, the chunked trace writer and the
chunked trace reader give exactly what their whole-array counterparts give."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canlayer.busload import BusLoadMeter, bus_load_from_frames
from hil.errors import RunError
from hil.run.results import load_trace
from plant_emulator.trace import TraceReader, TraceWriter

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


@pytest.mark.parametrize("rows", [0, 1, 6, 7, 13, 50])
@pytest.mark.parametrize("chunk_rows", [1, 3, 7, 100])
def test_reader_chunks_are_the_columns(tmp_path, rows, chunk_rows):
    cols = ("t_s", "angle_deg", "i_a")
    tw = TraceWriter(cols, directory=tmp_path / "parts", chunk=7)
    _fill(tw, rows)
    tw.close(tmp_path / "trace.npz")
    reader = TraceReader(tmp_path / "trace.npz")
    assert reader.columns == cols and len(reader) == rows and "i_a" in reader
    chunks = list(reader.chunks(("i_a", "t_s"), chunk_rows))
    assert [len(c["i_a"]) for c in chunks] == [min(chunk_rows, rows - i)
                                               for i in range(0, rows, chunk_rows)]
    with np.load(tmp_path / "trace.npz") as whole:
        for c in ("i_a", "t_s"):
            got = np.concatenate([ch[c] for ch in chunks]) if chunks else np.zeros(0)
            np.testing.assert_array_equal(got, whole[c])
            np.testing.assert_array_equal(reader[c], whole[c])
    with pytest.raises(KeyError, match="volts"):
        next(reader.chunks(("i_a", "volts")))


def test_reader_reads_any_savez_of_1d_columns(tmp_path):
    np.savez(tmp_path / "a.npz", state=np.array([0, 1, 2], np.int8), x=np.array([0.5, 1, 2]))
    reader = TraceReader(tmp_path / "a.npz")
    assert reader["state"].dtype == np.int8
    assert [c["state"].tolist() for c in reader.chunks(["state"], 2)] == [[0, 1], [2]]
    np.savez_compressed(tmp_path / "z.npz", x=np.arange(5.0))  # deflated members stream too
    assert TraceReader(tmp_path / "z.npz")["x"].tolist() == [0, 1, 2, 3, 4]


def test_reader_refuses_what_is_no_trace(tmp_path):
    np.savez(tmp_path / "uneven.npz", a=np.zeros(2), b=np.zeros(3), c=np.zeros(3))
    with pytest.raises(ValueError, match="bad: a$"):  # the odd one out, even if it is first
        TraceReader(tmp_path / "uneven.npz")
    np.savez(tmp_path / "good.npz", a=np.arange(1000.0))
    (tmp_path / "torn.npz").write_bytes((tmp_path / "good.npz").read_bytes()[:500])
    with pytest.raises(ValueError):
        TraceReader(tmp_path / "torn.npz")
    with pytest.raises(RunError, match="not a trace"):
        load_trace_of(tmp_path, "torn.npz")


def load_trace_of(tmp_path, name):
    (tmp_path / "run").mkdir(exist_ok=True)
    (tmp_path / "run" / "trace.npz").write_bytes((tmp_path / name).read_bytes())
    return load_trace(tmp_path / "run")


def test_reader_holds_one_chunk_not_a_column(tmp_path):
    """Reading a 3.2 MB column in chunks allocates about one chunk (32 KB), never the column."""
    tw = TraceWriter(("x", "y"), directory=tmp_path / "parts", chunk=4096)
    _fill(tw, 400_000)
    tw.close(tmp_path / "trace.npz")
    reader = TraceReader(tmp_path / "trace.npz")
    tracemalloc.start()
    try:
        total = 0.0
        for c in reader.chunks(("x", "y")):
            total += float(c["x"][-1])
        _, peak_b = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert total > 0 and peak_b < 0.3e6, peak_b


def test_packing_a_long_trace_keeps_saying_it_is_alive(tmp_path):
    """Packing an hour's trace takes seconds; the plant's heartbeat goes on meanwhile (else
    the runner's stall watch stopped a finished one-hour run)."""
    tw = TraceWriter(("x", "y"), directory=tmp_path / "parts", chunk=4096)
    _fill(tw, 300_000)  # 2 x 2.4 MB: 3 blocks of 1 MB a column
    beats = []
    tw.close(tmp_path / "trace.npz", alive=lambda: beats.append(1))
    assert len(beats) == 6
    assert TraceReader(tmp_path / "trace.npz")["y"][-1] == 299_999 * 10.0 + 1 + 0.25
