"""Tracking metrics of a throttle run, computed from per-tick traces.

All inputs are per-tick arrays of equal length (one entry per 1 ms ECU tick): time
``t_ms`` [ms], the ``setpoint_pct`` the ECU used [%] and the true plate position
``pos_pct`` [%].  ``error = setpoint - position`` [%].

Ticks are *evaluated* only where ``run_mask`` is True (ECU in RUN) and ``t_ms >=
t_ms[0] + 300`` (the first 0.3 s of every profile is an initial hold).

Definitions (see the helpers for details):

* ``rms_error_pct`` / ``max_abs_error_pct``: RMS and maximum of ``|error|`` over the
  evaluated ticks [%].  The sum of squares is exact, then rounded once (``math.fsum``), so it
  does not depend on the order or the chunks it is summed in.
* Steps: a step is a setpoint change of more than 1 % between consecutive ticks; changes
  less than or equal to 5 ticks (5 ms) apart are merged into one step (from the value
  before the first change to the value after the last one).  Only steps starting on an
  evaluated tick count.  The largest by magnitude (earliest on ties) is analysed over its
  *window*: from its first changed tick up to (excluding) the next step's first tick or
  the end of the evaluated stretch it lies in, whichever comes first.

  - ``step_from_pct``, ``step_to_pct`` [%], ``step_t_ms`` (time of the first changed tick).
  - ``rise_time_ms``: time from the position first reaching 10 % to first reaching 90 %
    of the way from ``step_from`` to ``step_to`` (linear interpolation between ticks).
  - ``overshoot_pct``: largest excursion of the position beyond ``step_to`` in the
    window, in % of the step size (0 if it never goes beyond).
  - ``settling_time_ms``: from ``step_t_ms`` to the first tick after which ``|error|``
    stays within ``settling_band_pct`` % of the step size until the window ends (None if
    it is still outside the band on the window's last tick).
  - ``steady_state_error_pct``: ``|mean(setpoint) - mean(position)|`` over the last
    100 ms of the window (the whole window if shorter) [%].

* Stick: the plate stands still at tick k if ``|pos[k] - pos[k-1]| < stick_vel_pct_s *
  dt`` (dt = tick spacing, 1 ms) with both ticks evaluated.  For each maximal run of
  still ticks ``a..b``, the plate stands still from ``t[a-1]`` to ``t[b]``; the stick time
  is ``t[b] - t_c`` where ``t_c`` is when the setpoint first moves more than
  ``stick_move_pct`` away from ``setpoint[a-1]`` (linear interpolation between ticks;
  0 if it never does within the run).  ``max_stick_ms`` is the largest stick time [ms]
  (0 if there is no still run), ``stick_events`` the number of runs with a stick time
  above 5 ms.

Values that cannot be computed (no evaluated tick, no step, position never reaching the
90 % level, ...) are None.  Everything else is a Python float, except the integer
``stick_events``.

:func:`compute_metrics` takes whole arrays and is the reference; :func:`tracking_metrics`
gives the same results, to the bit, from a run read in chunks, in memory bounded by the chunk
size whatever the run's length (the runner's metrics of a long run).  Both are built from the
same per-concept blocks (the ``_Rise``, ``_Settling``, ... accumulators, fed once with whole
arrays or chunk by chunk), so each definition is written once.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Step",
    "STEP_MIN_CHANGE_PCT",
    "STEP_MERGE_TICKS",
    "SS_WINDOW_MS",
    "STICK_EVENT_MS",
    "evaluated_mask",
    "detect_steps",
    "step_window",
    "crossing_time_ms",
    "rise_time_ms",
    "overshoot_pct",
    "settling_time_ms",
    "steady_state_error_pct",
    "still_runs",
    "stick_times_ms",
    "compute_metrics",
    "TickChunk",
    "tracking_metrics",
]

STEP_MIN_CHANGE_PCT = 1.0
"""A step is a setpoint change of more than this between consecutive ticks [%]."""
STEP_MERGE_TICKS = 5
"""Changes at most this many ticks (ms) apart are merged into one step."""
SS_WINDOW_MS = 100.0
"""Steady-state error averaging window before the end of a step window [ms]."""
STICK_EVENT_MS = 5.0
"""A still run with a stick time above this counts as a stick event [ms]."""
INITIAL_HOLD_MS = 300.0
"""Initial hold at the start of a run, never evaluated [ms]."""
STEP_KEYS = ("step_from_pct", "step_to_pct", "step_t_ms", "rise_time_ms", "overshoot_pct",
             "settling_time_ms", "steady_state_error_pct")


@dataclass(frozen=True)
class Step:
    """A (merged) setpoint step: ticks ``first..last`` changed, from/to values in %."""

    first: int
    last: int
    from_pct: float
    to_pct: float

    @property
    def size_pct(self) -> float:
        """Signed step size ``to - from`` [%]."""
        return self.to_pct - self.from_pct


def _as_1d(name: str, x: np.ndarray, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if n is not None and a.size != n:
        raise ValueError(f"{name} has {a.size} samples, expected {n}")
    return a


def _checked(t_ms: np.ndarray, setpoint_pct: np.ndarray, pos_pct: np.ndarray,
             run_mask: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """The arrays as float64 (the mask as bool, or None), refusing other shapes."""
    t = _as_1d("t_ms", t_ms)
    n = t.size
    rm = None if run_mask is None else np.asarray(run_mask, dtype=bool)
    if rm is not None and rm.shape != (n,):
        raise ValueError(f"run_mask has shape {rm.shape}, expected ({n},)")
    return t, _as_1d("setpoint_pct", setpoint_pct, n), _as_1d("pos_pct", pos_pct, n), rm


def _evaluated(t_ms: np.ndarray, run_mask: np.ndarray, t_start_ms: float) -> np.ndarray:
    """``run_mask`` and past the initial hold of a run that started at ``t_start_ms``."""
    return run_mask & (t_ms >= t_start_ms + INITIAL_HOLD_MS)


def evaluated_mask(t_ms: np.ndarray, run_mask: np.ndarray | None = None) -> np.ndarray:
    """Ticks that are evaluated: ``run_mask`` and ``t_ms >= t_ms[0] + 300 ms``."""
    t = np.asarray(t_ms, dtype=np.float64)
    ok = np.ones(t.shape, dtype=bool) if run_mask is None else np.asarray(run_mask, dtype=bool)
    if t.size == 0:
        return ok.copy()
    return _evaluated(t, ok, t[0])


def detect_steps(
    setpoint_pct: np.ndarray,
    min_change_pct: float = STEP_MIN_CHANGE_PCT,
    merge_ticks: int = STEP_MERGE_TICKS,
) -> list[Step]:
    """Setpoint steps: changes ``|sp[k] - sp[k-1]| > min_change_pct``, merged if their tick
    indices are at most ``merge_ticks`` apart.  A merged step goes from ``sp[first-1]`` to
    ``sp[last]``.  Returned in time order.
    """
    sp = np.asarray(setpoint_pct, dtype=np.float64)
    idx = np.flatnonzero(np.abs(np.diff(sp)) > min_change_pct) + 1
    steps: list[Step] = []
    if idx.size == 0:
        return steps
    breaks = np.flatnonzero(np.diff(idx) > merge_ticks)
    firsts = np.concatenate(([idx[0]], idx[breaks + 1]))
    lasts = np.concatenate((idx[breaks], [idx[-1]]))
    for a, b in zip(firsts, lasts, strict=True):
        steps.append(Step(int(a), int(b), float(sp[a - 1]), float(sp[b])))
    return steps


def step_window(step_first: int, next_first: int | None, evaluated: np.ndarray) -> int:
    """End (exclusive) of a step's analysis window: the next step's first tick or the end
    of the contiguous evaluated stretch containing ``step_first``, whichever is earlier."""
    ev = np.asarray(evaluated, dtype=bool)
    outside = np.flatnonzero(~ev[step_first:])
    stop = step_first + int(outside[0]) if outside.size else ev.size
    if next_first is not None:
        stop = min(stop, next_first)
    return stop


def crossing_time_ms(t_ms: np.ndarray, y: np.ndarray, level: float,
                     strict: bool = False) -> float | None:
    """First time [ms] at which ``y`` reaches ``level`` from below (``y >= level``; ``y >
    level`` if ``strict``), linearly interpolated between the tick before and the tick it is
    reached; ``t[0]`` if ``y[0]`` is already there; None if never reached."""
    t = np.asarray(t_ms, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    hit = np.flatnonzero(y > level if strict else y >= level)
    if hit.size == 0:
        return None
    i = int(hit[0])
    if i == 0:
        return float(t[0])
    y0, y1 = y[i - 1], y[i]
    frac = (level - y0) / (y1 - y0)
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


# ----------------------------------------------------------------- per-concept accumulators
# Each is fed once with whole arrays (the whole-array helpers) or chunk by chunk, in tick
# order (the streamed metrics), and gives the same result either way.


class _FirstCrossing:
    """:func:`crossing_time_ms` over ticks fed in chunks: the last tick seen is kept, so a
    crossing between two chunks is interpolated as within one."""

    def __init__(self, level: float, strict: bool = False) -> None:
        self.level = level
        self.strict = strict
        self.time_ms: float | None = None
        self._last: tuple[float, float] | None = None  # (t, y) of the last tick fed

    def feed(self, t_ms: np.ndarray, y: np.ndarray) -> None:
        if self.time_ms is not None or len(t_ms) == 0:
            return
        if self._last is not None:  # not reached there, so the crossing is at index >= 1
            t_ms = np.concatenate(([self._last[0]], t_ms))
            y = np.concatenate(([self._last[1]], y))
        self.time_ms = crossing_time_ms(t_ms, y, self.level, self.strict)
        self._last = (t_ms[-1], y[-1])


class _Rise:
    """:func:`rise_time_ms` over ticks fed in chunks (the first one holding the tick before
    the step)."""

    def __init__(self, from_pct: float, to_pct: float, lo: float = 0.1, hi: float = 0.9) -> None:
        self.from_pct = from_pct
        self.size_pct = to_pct - from_pct
        self.lo = _FirstCrossing(lo)
        self.hi = _FirstCrossing(hi)

    def feed(self, t_ms: np.ndarray, pos_pct: np.ndarray) -> None:
        if self.size_pct == 0:
            return
        frac = (np.asarray(pos_pct, dtype=np.float64) - self.from_pct) / self.size_pct
        self.lo.feed(t_ms, frac)
        self.hi.feed(t_ms, frac)

    def result(self) -> float | None:
        t_lo, t_hi = self.lo.time_ms, self.hi.time_ms
        if self.size_pct == 0 or t_lo is None or t_hi is None:
            return None
        return max(t_hi - t_lo, 0.0)


class _Overshoot:
    """:func:`overshoot_pct` over positions fed in chunks: a running maximum."""

    def __init__(self, from_pct: float, to_pct: float) -> None:
        self.to_pct = to_pct
        self.size_pct = to_pct - from_pct
        self.beyond_max_pct: float | None = None

    def feed(self, pos_pct: np.ndarray) -> None:
        pos = np.asarray(pos_pct, dtype=np.float64)
        if self.size_pct == 0 or pos.size == 0:
            return
        m = ((pos - self.to_pct) * np.sign(self.size_pct)).max()
        if self.beyond_max_pct is None or m > self.beyond_max_pct:
            self.beyond_max_pct = m

    def result(self) -> float | None:
        if self.beyond_max_pct is None:
            return None
        return float(max(self.beyond_max_pct, 0.0) / abs(self.size_pct) * 100.0)


class _Settling:
    """:func:`settling_time_ms` over ticks fed in chunks: the time of the first tick after the
    last out-of-band one is all that is kept."""

    def __init__(self, band_pct: float) -> None:
        self.band_pct = band_pct
        self.t_first_ms: float | None = None
        self.t_settled_ms: float | None = None  # None while the latest tick is out of band

    def feed(self, t_ms: np.ndarray, error_pct: np.ndarray) -> None:
        t = np.asarray(t_ms, dtype=np.float64)
        if t.size == 0:
            return
        if self.t_first_ms is None:
            self.t_first_ms = self.t_settled_ms = t[0]
        out = np.flatnonzero(np.abs(np.asarray(error_pct, dtype=np.float64)) > self.band_pct)
        if out.size:
            j = int(out[-1]) + 1
            self.t_settled_ms = t[j] if j < t.size else None
        elif self.t_settled_ms is None:  # the last out-of-band tick ended the previous chunk
            self.t_settled_ms = t[0]

    def result(self) -> float | None:
        if self.t_first_ms is None or self.t_settled_ms is None:
            return None
        return float(self.t_settled_ms - self.t_first_ms)


class _Tail:
    """:func:`steady_state_error_pct` over ticks fed in chunks: only the ticks within
    ``window_ms`` of the latest are kept (t_ms increasing: a dropped tick can never be back
    in the window), about ``window_ms`` ticks."""

    def __init__(self, window_ms: float = SS_WINDOW_MS) -> None:
        self.window_ms = window_ms
        self.t_ms = self.sp_pct = self.pos_pct = np.zeros(0)

    def feed(self, t_ms: np.ndarray, setpoint_pct: np.ndarray, pos_pct: np.ndarray) -> None:
        t = np.concatenate((self.t_ms, np.asarray(t_ms, dtype=np.float64)))
        if t.size == 0:
            return
        keep = t > t[-1] - self.window_ms
        self.t_ms = t[keep]
        self.sp_pct = np.concatenate((self.sp_pct, np.asarray(setpoint_pct, np.float64)))[keep]
        self.pos_pct = np.concatenate((self.pos_pct, np.asarray(pos_pct, np.float64)))[keep]

    def result(self) -> float | None:
        if self.t_ms.size == 0:
            return None
        return float(abs(self.sp_pct.mean() - self.pos_pct.mean()))


class _Stick:
    """:func:`stick_time_ms` of one still run fed in chunks (the first one starting at the tick
    before the run, whose setpoint is ``anchor_pct``)."""

    def __init__(self, anchor_pct: float, move_pct: float) -> None:
        self.anchor_pct = anchor_pct
        self.moved = _FirstCrossing(move_pct, strict=True)

    def feed(self, t_ms: np.ndarray, setpoint_pct: np.ndarray) -> None:
        self.moved.feed(t_ms, np.abs(np.asarray(setpoint_pct, np.float64) - self.anchor_pct))

    def result(self, t_end_ms: float) -> float:
        """The stick time of the run ending on the tick at ``t_end_ms``."""
        t_c = self.moved.time_ms
        return 0.0 if t_c is None else float(t_end_ms - t_c)


def rise_time_ms(
    t_ms: np.ndarray,
    pos_pct: np.ndarray,
    from_pct: float,
    to_pct: float,
    lo: float = 0.1,
    hi: float = 0.9,
) -> float | None:
    """10-90 % rise time [ms] of ``pos_pct`` for a step ``from_pct -> to_pct`` (either
    direction).  The arrays should start at the last tick before the step.  Each level
    crossing is linearly interpolated between ticks; None if the 90 % level is never
    reached or the step has zero size."""
    r = _Rise(from_pct, to_pct, lo, hi)
    r.feed(t_ms, pos_pct)
    return r.result()


def overshoot_pct(pos_pct: np.ndarray, from_pct: float, to_pct: float) -> float | None:
    """Largest excursion of ``pos_pct`` beyond ``to_pct`` (away from ``from_pct``) in % of
    the step size ``|to - from|``; 0 if it never goes beyond; None for a zero-size step
    or an empty window."""
    o = _Overshoot(from_pct, to_pct)
    o.feed(pos_pct)
    return o.result()


def settling_time_ms(t_ms: np.ndarray, error_pct: np.ndarray, band_pct: float) -> float | None:
    """Time [ms] from ``t_ms[0]`` (the step) until ``|error_pct|`` stays within
    ``band_pct`` (absolute, in %) up to the end of the arrays: ``t[j] - t[0]`` where ``j``
    is the first tick after the last out-of-band tick (0 if never out of band).  None if
    the last tick is out of band (not settled within the window) or the arrays are empty."""
    s = _Settling(band_pct)
    s.feed(t_ms, error_pct)
    return s.result()


def steady_state_error_pct(
    t_ms: np.ndarray, setpoint_pct: np.ndarray, pos_pct: np.ndarray, window_ms: float = SS_WINDOW_MS
) -> float | None:
    """``|mean(setpoint) - mean(position)|`` [%] over the ticks with ``t > t[-1] -
    window_ms`` (the last 100 ms of the arrays, or all of them if shorter); None if empty."""
    tail = _Tail(window_ms)
    tail.feed(t_ms, setpoint_pct, pos_pct)
    return tail.result()


def still_runs(
    t_ms: np.ndarray, pos_pct: np.ndarray, vel_pct_s: float, evaluated: np.ndarray | None = None
) -> list[tuple[int, int]]:
    """Maximal runs ``(a, b)`` (inclusive tick indices, ``a >= 1``) of still ticks: tick k is
    still if ``|pos[k] - pos[k-1]| < vel_pct_s * (t[k] - t[k-1]) / 1000`` and ticks k-1 and
    k are both evaluated."""
    t = np.asarray(t_ms, dtype=np.float64)
    pos = np.asarray(pos_pct, dtype=np.float64)
    if pos.size < 2:
        return []
    still = np.abs(np.diff(pos)) < vel_pct_s * np.diff(t) / 1000.0
    if evaluated is not None:
        ev = np.asarray(evaluated, dtype=bool)
        still &= ev[1:] & ev[:-1]
    # still[j] refers to tick j + 1.
    padded = np.concatenate(([False], still, [False])).astype(np.int8)
    d = np.diff(padded)
    starts = np.flatnonzero(d == 1) + 1
    ends = np.flatnonzero(d == -1)
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def stick_time_ms(
    t_ms: np.ndarray, setpoint_pct: np.ndarray, run: tuple[int, int], move_pct: float
) -> float:
    """Stick time [ms] of one still run ``(a, b)``: ``t[b] - t_c`` with ``t_c`` the
    (interpolated) moment the setpoint first moves more than ``move_pct`` away from
    ``setpoint[a-1]``; 0 if it never does by tick ``b``."""
    a, b = run
    t = np.asarray(t_ms, dtype=np.float64)[a - 1 : b + 1]
    sp = np.asarray(setpoint_pct, dtype=np.float64)[a - 1 : b + 1]
    stick = _Stick(sp[0], move_pct)
    stick.feed(t, sp)
    return stick.result(t[-1])


def stick_times_ms(
    t_ms: np.ndarray,
    setpoint_pct: np.ndarray,
    pos_pct: np.ndarray,
    vel_pct_s: float,
    move_pct: float,
    evaluated: np.ndarray | None = None,
) -> list[float]:
    """Stick time [ms] of every maximal still run (:func:`still_runs`, :func:`stick_time_ms`)."""
    runs = still_runs(t_ms, pos_pct, vel_pct_s, evaluated)
    return [stick_time_ms(t_ms, setpoint_pct, r, move_pct) for r in runs]


class _ExactSum:
    """A float sum independent of how its values are split into chunks: the exact sum so far
    is kept as a few floats (each the rounded remainder of the ones before: at most ~40, in
    practice 1-3) and :meth:`value` rounds it once, as ``math.fsum`` of all values would."""

    def __init__(self) -> None:
        self._terms: list[float] = []

    def add(self, values: np.ndarray) -> None:
        vals = self._terms + np.asarray(values, dtype=np.float64).tolist()
        terms: list[float] = []
        while True:
            r = math.fsum(vals + [-x for x in terms])  # the exact remainder, rounded
            if r == 0.0 or not math.isfinite(r):
                break  # exact (a nonzero remainder of floats never rounds to 0), or inf/nan
            terms.append(r)
        self._terms = terms if math.isfinite(r) else [r]

    def value(self) -> float:
        return math.fsum(self._terms)


class _ErrorStats:
    """RMS and maximum of ``|error|`` over the evaluated ticks, fed in chunks."""

    def __init__(self) -> None:
        self.squares = _ExactSum()
        self.n = 0
        self.max_abs_pct: float | None = None

    def feed(self, error_pct: np.ndarray) -> None:
        if error_pct.size == 0:
            return
        self.squares.add(error_pct**2)
        self.n += error_pct.size
        m = float(np.max(np.abs(error_pct)))
        if self.max_abs_pct is None or m > self.max_abs_pct:
            self.max_abs_pct = m

    def result(self) -> dict[str, float | None]:
        rms = math.sqrt(self.squares.value() / self.n) if self.n else None
        return {"rms_error_pct": rms, "max_abs_error_pct": self.max_abs_pct}


class _StickStats:
    """``max_stick_ms`` (0 without a still run) and ``stick_events`` of stick times fed one by
    one."""

    def __init__(self) -> None:
        self.max_ms: float | None = None
        self.events = 0

    def add(self, stick_ms: float) -> None:
        if self.max_ms is None or stick_ms > self.max_ms:  # as max(): the first of equals
            self.max_ms = stick_ms
        self.events += stick_ms > STICK_EVENT_MS

    def result(self) -> dict[str, float | int]:
        return {"max_stick_ms": float(0.0 if self.max_ms is None else self.max_ms),
                "stick_events": int(self.events)}


class _StepWindow:
    """The analysis of one step over its window, fed in chunks: the first chunk starts at the
    tick before the step (the rise time's anchor), which the other quantities skip."""

    def __init__(self, step: Step, settle_band_pct: float) -> None:
        self.step = step
        self.t_step_ms: float | None = None
        self.rise = _Rise(step.from_pct, step.to_pct)
        self.overshoot = _Overshoot(step.from_pct, step.to_pct)
        self.settling = _Settling(settle_band_pct / 100.0 * abs(step.size_pct))
        self.tail = _Tail()

    def feed(self, t_ms: np.ndarray, sp_pct: np.ndarray, pos_pct: np.ndarray) -> None:
        self.rise.feed(t_ms, pos_pct)
        if self.t_step_ms is None:  # drop the anchor tick
            t_ms, sp_pct, pos_pct = t_ms[1:], sp_pct[1:], pos_pct[1:]
            self.t_step_ms = float(t_ms[0])
        self.overshoot.feed(pos_pct)
        self.settling.feed(t_ms, sp_pct - pos_pct)
        self.tail.feed(t_ms, sp_pct, pos_pct)

    def result(self) -> dict[str, float | None]:
        return {"step_from_pct": self.step.from_pct, "step_to_pct": self.step.to_pct,
                "step_t_ms": self.t_step_ms, "rise_time_ms": self.rise.result(),
                "overshoot_pct": self.overshoot.result(),
                "settling_time_ms": self.settling.result(),
                "steady_state_error_pct": self.tail.result()}


def _step_metrics(
    t: np.ndarray,
    sp: np.ndarray,
    pos: np.ndarray,
    evaluated: np.ndarray,
    settle_band_pct: float,
) -> dict[str, float | None]:
    all_steps = detect_steps(sp)
    steps = [s for s in all_steps if evaluated[s.first]]
    if not steps:
        return dict.fromkeys(STEP_KEYS)
    best = max(steps, key=lambda s: abs(s.size_pct))  # max() keeps the earliest on ties
    later = [s.first for s in all_steps if s.first > best.first]
    stop = step_window(best.first, later[0] if later else None, evaluated)
    pre = best.first - 1  # the rise time's interpolation anchor
    window = _StepWindow(best, settle_band_pct)
    window.feed(t[pre:stop], sp[pre:stop], pos[pre:stop])
    return window.result()


def compute_metrics(
    t_ms: np.ndarray,
    setpoint_pct: np.ndarray,
    pos_pct: np.ndarray,
    run_mask: np.ndarray | None = None,
    *,
    settle_band_pct: float = 2.0,
    stick_vel_pct_s: float = 0.5,
    stick_move_pct: float = 0.2,
) -> dict[str, float | int | None]:
    """Tracking metrics of one run (see the module docstring for all definitions).

    Keys: ``rms_error_pct``, ``max_abs_error_pct``, ``step_from_pct``, ``step_to_pct``,
    ``step_t_ms``, ``rise_time_ms``, ``overshoot_pct``, ``settling_time_ms``,
    ``settling_band_pct`` (= ``settle_band_pct``, % of the step size),
    ``steady_state_error_pct``, ``max_stick_ms``, ``stick_events``.
    """
    t, sp, pos, rm = _checked(t_ms, setpoint_pct, pos_pct, run_mask)
    ev = evaluated_mask(t, rm)

    errors = _ErrorStats()
    errors.feed((sp - pos)[ev])
    sticks = _StickStats()
    for s in stick_times_ms(t, sp, pos, stick_vel_pct_s, stick_move_pct, ev):
        sticks.add(s)
    return _result(errors, _step_metrics(t, sp, pos, ev, settle_band_pct), settle_band_pct,
                   sticks)


def _result(errors: _ErrorStats, step: dict[str, float | None], settle_band_pct: float,
            sticks: _StickStats) -> dict[str, float | int | None]:
    return {**errors.result(), **step, "settling_band_pct": float(settle_band_pct),
            **sticks.result()}


# ------------------------------------------------------------------------- streamed metrics

TickChunk = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]
"""Aligned chunks of ``t_ms``, ``setpoint_pct``, ``pos_pct`` and ``run_mask`` (None: all)."""


@dataclass(frozen=True)
class _Ticks:
    """One chunk with the previous chunk's last tick in front (``lead`` = 1; 0 for the first
    chunk), so the helpers that compare consecutive ticks see every pair exactly once. Entry
    ``i`` is tick ``offset + i`` of the run."""

    offset: int
    lead: int
    t_ms: np.ndarray
    sp_pct: np.ndarray
    pos_pct: np.ndarray
    evaluated: np.ndarray


def _overlapping(chunks: Iterable[TickChunk]) -> Iterator[_Ticks]:
    t_start_ms: float | None = None
    prev: tuple[np.ndarray, ...] | None = None  # the last tick so far, one entry per array
    start = 0
    for raw in chunks:
        t, sp, pos, run = _checked(*raw)
        n = t.size
        run = np.ones(n, dtype=bool) if run is None else run
        if n == 0:
            continue
        if t_start_ms is None:
            t_start_ms = t[0]
        cols = (t, sp, pos, _evaluated(t, run, t_start_ms))
        if prev is not None:
            cols = tuple(np.concatenate((p, c)) for p, c in zip(prev, cols, strict=True))
        if np.any(np.diff(cols[0]) <= 0):  # the tail buffers rely on it
            raise ValueError("t_ms must increase from tick to tick")
        lead = 0 if prev is None else 1
        yield _Ticks(start - lead, lead, *cols)
        prev = tuple(c[-1:] for c in cols)
        start += n


class _StepSearch:
    """The largest evaluated step (:func:`detect_steps`, merged across chunks) and the first
    tick of the step after it, from chunks: only the latest step and the best are kept."""

    def __init__(self) -> None:
        self.open: tuple[Step, bool] | None = None  # the latest step (may still grow), evaluated
        self.best: Step | None = None
        self.best_next: int | None = None  # first tick of the step after the best

    def feed(self, ticks: _Ticks) -> None:
        for s in detect_steps(ticks.sp_pct):  # s.first >= 1: a change onto a new tick
            step = Step(s.first + ticks.offset, s.last + ticks.offset, s.from_pct, s.to_pct)
            if self.open is not None and step.first - self.open[0].last <= STEP_MERGE_TICKS:
                o = self.open[0]  # the same merge rule across a chunk boundary
                self.open = (Step(o.first, step.last, o.from_pct, step.to_pct), self.open[1])
            else:
                self._close(step.first)
                self.open = (step, bool(ticks.evaluated[s.first]))

    def _close(self, next_first: int | None) -> None:
        if self.open is None:
            return
        step, evaluated = self.open
        if evaluated and (self.best is None or abs(step.size_pct) > abs(self.best.size_pct)):
            self.best, self.best_next = step, next_first  # strictly larger: earliest on ties
        self.open = None

    def finish(self) -> tuple[Step, int | None] | None:
        self._close(None)
        return None if self.best is None else (self.best, self.best_next)


class _StillRuns:
    """Stick times of the still runs (:func:`still_runs`, :func:`stick_time_ms`) from chunks:
    a run reaching a chunk's end stays open into the next one."""

    def __init__(self, vel_pct_s: float, move_pct: float) -> None:
        self.vel_pct_s = vel_pct_s
        self.move_pct = move_pct
        self.stats = _StickStats()
        self.open: tuple[_Stick, float] | None = None  # its stick, the time of its last tick

    def feed(self, ticks: _Ticks) -> None:
        runs = still_runs(ticks.t_ms, ticks.pos_pct, self.vel_pct_s, ticks.evaluated)
        continued = bool(runs) and runs[0][0] == 1 and self.open is not None
        if self.open is not None and not continued:
            self._close()
        for a, b in runs:
            if a == 1 and continued:  # entry 0 was the open run's last tick, already fed
                stick = self.open[0]
                stick.feed(ticks.t_ms[1 : b + 1], ticks.sp_pct[1 : b + 1])
            else:
                stick = _Stick(ticks.sp_pct[a - 1], self.move_pct)
                stick.feed(ticks.t_ms[a - 1 : b + 1], ticks.sp_pct[a - 1 : b + 1])
            self.open = (stick, ticks.t_ms[b])
            if b < ticks.t_ms.size - 1:  # ended within the chunk
                self._close()

    def _close(self) -> None:
        stick, t_end_ms = self.open
        self.stats.add(stick.result(t_end_ms))
        self.open = None

    def finish(self) -> _StickStats:
        if self.open is not None:
            self._close()
        return self.stats


def _analyse_window(chunks: Iterable[TickChunk], step: Step, next_first: int | None,
                    settle_band_pct: float) -> dict[str, float | None]:
    """:class:`_StepWindow` of ``step`` fed from chunks, from the tick before it up to
    :func:`step_window`'s end; the chunks after the window are not read."""
    window = _StepWindow(step, settle_band_pct)
    for ticks in _overlapping(chunks):
        n = ticks.t_ms.size
        a = step.first - ticks.offset  # the step's entry in this chunk
        if a >= n:
            continue
        lo = max(a, ticks.lead)
        nxt = None if next_first is None else next_first - ticks.offset
        stop = step_window(lo, nxt, ticks.evaluated)
        if stop > lo:
            first = lo - 1 if lo == a else lo  # the anchor tick in front of the first chunk
            window.feed(ticks.t_ms[first:stop], ticks.sp_pct[first:stop],
                        ticks.pos_pct[first:stop])
        if stop < n:
            break
    return window.result()


def tracking_metrics(
    chunks: Callable[[], Iterable[TickChunk]],
    *,
    settle_band_pct: float = 2.0,
    stick_vel_pct_s: float = 0.5,
    stick_move_pct: float = 0.2,
) -> dict[str, float | int | None]:
    """:func:`compute_metrics` of a run read in chunks, equal to it to the bit, in memory
    bounded by the chunk size whatever the run's length.

    ``chunks()`` gives a fresh iterator over the run's aligned :data:`TickChunk` s in tick
    order (``t_ms`` increasing); it is called a second time when the run has a step, to
    analyse the largest one over its window once it is known (a step's window can last to the
    run's end, and its size is known only once its merged changes are over).
    """
    errors = _ErrorStats()
    steps = _StepSearch()
    still = _StillRuns(stick_vel_pct_s, stick_move_pct)
    for ticks in _overlapping(chunks()):
        new = slice(ticks.lead, None)
        errors.feed((ticks.sp_pct[new] - ticks.pos_pct[new])[ticks.evaluated[new]])
        steps.feed(ticks)
        still.feed(ticks)
    best = steps.finish()
    step = (dict.fromkeys(STEP_KEYS) if best is None
            else _analyse_window(chunks(), best[0], best[1], settle_band_pct))
    return _result(errors, step, settle_band_pct, still.finish())
