"""The runner's metrics of a run of any length in bounded memory: :func:`tracking_metrics` over
chunks gives exactly (to the bit) what the whole-array reference :func:`compute_metrics` gives,
whatever the chunk size: steps merged across a chunk boundary, still runs across one, a step's
window of any length (up to the whole run), on random traces and on real ones."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from hilrun import run_scenario
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.etb.metrics import etb_metrics
from hil.etb.tracking import _ExactSum, compute_metrics, tracking_metrics
from plant_emulator.trace import Trace, TraceReader

CHUNK_ROWS = (1, 2, 3, 7, 40)


def _chunked(t, sp, pos, run, rows):
    """``tracking_metrics``'s source over whole arrays, ``rows`` ticks a chunk."""
    def chunks():
        for i in range(0, len(t), rows):
            yield t[i:i + rows], sp[i:i + rows], pos[i:i + rows], run[i:i + rows]
    return chunks


def _same(streamed: dict, whole: dict) -> None:
    assert list(streamed) == list(whole)  # also the order metrics.json is written in
    for k, v in whole.items():
        assert type(streamed[k]) is type(v) and streamed[k] == v, (k, streamed[k], v)


def _synthetic(n: int, seed: int, first_gap_ms: int, p_jump: float, alpha: float,
               noise_pct: float, p_stuck: float, p_toggle: float):
    """A trace with steps (some merged, some tied in size), lagging and stuck positions,
    overshoot-like noise and non-RUN stretches; ``t_ms`` increasing, mostly 1 ms apart."""
    rng = np.random.default_rng(seed)
    gaps = rng.choice([1, 1, 1, 1, 2, 3], size=n).astype(np.float64)
    if n:
        gaps[0] = 0.0
    if n > 1:
        gaps[1] = first_gap_ms  # past the initial hold sooner: more evaluated ticks
    t = 1000.0 + np.cumsum(gaps)
    levels = np.array([10.0, 20.0, 50.0, 80.0, 90.0])  # few levels: steps of equal size
    sp = np.empty(n)
    pos = np.empty(n)
    run = np.empty(n, dtype=bool)
    level, p, on, stuck = 10.0, 10.0, True, 0
    for k in range(n):
        u = rng.random()
        if u < p_jump:
            level = float(rng.choice(levels))
        elif u < 2 * p_jump:
            level += float(rng.choice([-1.5, -1.0, 1.0, 1.5]))  # 1.0 is no step, 1.5 is
        if rng.random() < p_stuck:
            stuck = int(rng.integers(1, 30))
        if stuck:
            stuck -= 1  # the plate stands still: a still run
        else:
            p = p + alpha * (level - p) + noise_pct * rng.standard_normal()
        if rng.random() < p_toggle:
            on = not on
        sp[k], pos[k], run[k] = level, p, on
    return t, sp, pos, run


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(0, 160), seed=st.integers(0, 2**32 - 1),
       first_gap_ms=st.sampled_from([1, 150, 300]),
       p_jump=st.sampled_from([0.0, 0.02, 0.1, 0.4]),
       alpha=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
       noise_pct=st.sampled_from([0.0, 1e-4, 0.5, 5.0]),
       p_stuck=st.sampled_from([0.0, 0.05, 0.3]),
       p_toggle=st.sampled_from([0.0, 0.01, 0.1]))
def test_chunked_metrics_equal_the_whole_array_reference(n, seed, first_gap_ms, p_jump, alpha,
                                                          noise_pct, p_stuck, p_toggle):
    t, sp, pos, run = _synthetic(n, seed, first_gap_ms, p_jump, alpha, noise_pct, p_stuck,
                                 p_toggle)
    whole = compute_metrics(t, sp, pos, run)
    for rows in CHUNK_ROWS:
        _same(tracking_metrics(_chunked(t, sp, pos, run, rows)), whole)


def _ticks(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.float64)


def test_a_step_merged_across_a_chunk_boundary():
    n = 1000
    sp = np.full(n, 10.0)
    sp[499:] = 40.0
    sp[503:] = 70.0  # 4 ticks later: one step 10 -> 70 across the boundary at 500
    pos = np.where(_ticks(n) < 520, 10.0, 70.0)
    run = np.ones(n, bool)
    whole = compute_metrics(_ticks(n), sp, pos, run)
    assert (whole["step_from_pct"], whole["step_to_pct"], whole["step_t_ms"]) == (10.0, 70.0, 499)
    for rows in (500, 501, 502, 503, 504):
        _same(tracking_metrics(_chunked(_ticks(n), sp, pos, run, rows)), whole)


def test_a_still_run_across_a_chunk_boundary():
    n = 1000
    sp = np.full(n, 50.0)
    sp[600:] = 50.5  # the setpoint moves while the plate stands still: stuck 600 -> 700
    pos = np.linspace(40.0, 60.0, n)
    pos[550:700] = pos[550]
    run = np.ones(n, bool)
    whole = compute_metrics(_ticks(n), sp, pos, run)
    assert whole["max_stick_ms"] == pytest.approx(100.0, abs=1.0) and whole["stick_events"] == 1
    for rows in (1, 2, 599, 600, 601, 650, 699, 700):
        _same(tracking_metrics(_chunked(_ticks(n), sp, pos, run, rows)), whole)


def test_a_step_window_as_long_as_the_run():
    """The 'step' profile: 80 % held to the end, the window is the whole rest of the run (its
    settling and steady-state error come from its last ticks, rise time from its first)."""
    n = 20_000
    sp = np.where(_ticks(n) < 300, 10.0, 80.0)
    k = np.maximum(_ticks(n) - 300, 0)
    pos = 10.0 + 70.0 * (1 - np.exp(-k / 30.0) * np.cos(k / 15.0))  # overshoots, settles
    run = np.ones(n, bool)
    whole = compute_metrics(_ticks(n), sp, pos, run)
    assert whole["overshoot_pct"] > 0 and whole["settling_time_ms"] is not None
    for rows in (7, 4096, 19_999):
        _same(tracking_metrics(_chunked(_ticks(n), sp, pos, run, rows)), whole)


def test_equal_steps_the_earliest_is_analysed():
    n = 3000
    sp = np.full(n, 10.0)
    sp[500:] = 50.0
    sp[1500:] = 10.0  # the same size down: the first one wins
    pos = sp.copy()
    run = np.ones(n, bool)
    whole = compute_metrics(_ticks(n), sp, pos, run)
    assert whole["step_t_ms"] == 500.0
    for rows in (1, 499, 500, 1500):
        _same(tracking_metrics(_chunked(_ticks(n), sp, pos, run, rows)), whole)


def test_time_must_increase_for_the_chunked_metrics():
    t = np.array([0.0, 1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="increase"):
        tracking_metrics(_chunked(t, t, t, np.ones(4, bool), 2))


@settings(max_examples=200, deadline=None)
@given(values=st.lists(st.floats(-1e12, 1e12, allow_nan=False) | st.sampled_from([1e-300, 3.0]),
                       max_size=60),
       rows=st.integers(1, 9))
def test_exact_sum_does_not_depend_on_the_chunks(values, rows):
    s = _ExactSum()
    for i in range(0, len(values), rows):
        s.add(np.array(values[i:i + rows]))
    assert s.value() == math.fsum(values)


def test_chunked_metrics_hold_one_chunk():
    """A 200 s 'step' run (a window of the whole run) in chunks: what the metrics allocate
    stays far below one whole column (1.6 MB)."""
    n = 200_000
    t = _ticks(n)
    sp = np.where(t < 300, 10.0, 80.0)
    pos = np.minimum(sp, 10.0 + t * 0.01)
    run = np.ones(n, bool)
    tracemalloc.start()
    try:
        tracking_metrics(_chunked(t, sp, pos, run, 4096))
        _, peak_b = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak_b < 0.5e6, peak_b


# ----------------------------------------------------------------------- real traces


class _Rows(Trace):
    """A trace read ``rows`` ticks a chunk whatever the reader is asked for."""

    def __init__(self, inner: Trace, rows: int) -> None:
        self.inner, self.rows, self.columns = inner, rows, inner.columns

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.inner[name]

    def chunks(self, columns, rows=0):
        return self.inner.chunks(columns, self.rows)


STATES = {"INIT": 0, "RUN": 1, "LIMP": 2}
VALUES = {"duty_max": 0.9}


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("streamed")
    return {p: run_scenario(out / p, profile=p, duration_s=d, seed=3)
            for p, d in (("step", 1.5), ("staircase", 2.0), ("track", 2.0))}


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["step", "staircase", "track"])
def test_real_traces_chunked_equal_whole(real_runs, profile):
    metrics, reader = real_runs[profile]
    assert isinstance(reader, TraceReader)
    whole_cols = {c: reader[c] for c in ("t_ms", "setpoint_pct", "pos_pct", "ecu_state")}
    ref = compute_metrics(whole_cols["t_ms"], whole_cols["setpoint_pct"],
                          whole_cols["pos_pct"], whole_cols["ecu_state"] == STATES["RUN"])
    assert ref["rms_error_pct"] is not None
    assert (ref["step_t_ms"] is None) == (profile == "track")  # its ramps are no steps
    for rows in (1, 7, 1000, 4096):
        m = etb_metrics(_Rows(reader, rows), VALUES, STATES)
        _same({k: m[k] for k in ref}, ref)
    # the runner's own metrics.json (read in chunks) is the reference's too
    assert {k: metrics[k] for k in ref} == ref
