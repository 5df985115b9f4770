"""Tracking metrics of a throttle run, computed from per-tick traces.

All inputs are per-tick arrays of equal length (one entry per 1 ms ECU tick): time
``t_ms`` [ms], the ``setpoint_pct`` the ECU used [%] and the true plate position
``pos_pct`` [%].  ``error = setpoint - position`` [%].

Ticks are *evaluated* only where ``run_mask`` is True (ECU in RUN) and ``t_ms >=
t_ms[0] + 300`` (the first 0.3 s of every profile is an initial hold).

Definitions (see the helpers for details):

* ``rms_error_pct`` / ``max_abs_error_pct``: RMS and maximum of ``|error|`` over the
  evaluated ticks [%].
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
"""

from __future__ import annotations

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


def evaluated_mask(t_ms: np.ndarray, run_mask: np.ndarray | None = None) -> np.ndarray:
    """Ticks that are evaluated: ``run_mask`` and ``t_ms >= t_ms[0] + 300 ms``."""
    t = np.asarray(t_ms, dtype=np.float64)
    ok = np.ones(t.shape, dtype=bool) if run_mask is None else np.asarray(run_mask, dtype=bool)
    if t.size == 0:
        return ok.copy()
    return ok & (t >= t[0] + INITIAL_HOLD_MS)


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


def crossing_time_ms(t_ms: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """First time [ms] at which ``y`` reaches ``level`` from below (``y >= level``),
    linearly interpolated between the tick before and the tick it is reached; ``t[0]`` if
    ``y[0]`` is already at or above it; None if never reached."""
    t = np.asarray(t_ms, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    hit = np.flatnonzero(y >= level)
    if hit.size == 0:
        return None
    i = int(hit[0])
    if i == 0:
        return float(t[0])
    y0, y1 = y[i - 1], y[i]
    frac = (level - y0) / (y1 - y0)
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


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
    size = to_pct - from_pct
    if size == 0:
        return None
    frac = (np.asarray(pos_pct, dtype=np.float64) - from_pct) / size
    t_lo = crossing_time_ms(t_ms, frac, lo)
    t_hi = crossing_time_ms(t_ms, frac, hi)
    if t_lo is None or t_hi is None:
        return None
    return max(t_hi - t_lo, 0.0)


def overshoot_pct(pos_pct: np.ndarray, from_pct: float, to_pct: float) -> float | None:
    """Largest excursion of ``pos_pct`` beyond ``to_pct`` (away from ``from_pct``) in % of
    the step size ``|to - from|``; 0 if it never goes beyond; None for a zero-size step
    or an empty window."""
    size = to_pct - from_pct
    pos = np.asarray(pos_pct, dtype=np.float64)
    if size == 0 or pos.size == 0:
        return None
    beyond = (pos - to_pct) * np.sign(size)
    return float(max(beyond.max(), 0.0) / abs(size) * 100.0)


def settling_time_ms(t_ms: np.ndarray, error_pct: np.ndarray, band_pct: float) -> float | None:
    """Time [ms] from ``t_ms[0]`` (the step) until ``|error_pct|`` stays within
    ``band_pct`` (absolute, in %) up to the end of the arrays: ``t[j] - t[0]`` where ``j``
    is the first tick after the last out-of-band tick (0 if never out of band).  None if
    the last tick is out of band (not settled within the window) or the arrays are empty."""
    t = np.asarray(t_ms, dtype=np.float64)
    err = np.abs(np.asarray(error_pct, dtype=np.float64))
    if err.size == 0:
        return None
    out = np.flatnonzero(err > band_pct)
    if out.size == 0:
        return 0.0
    j = int(out[-1]) + 1
    if j >= err.size:
        return None
    return float(t[j] - t[0])


def steady_state_error_pct(
    t_ms: np.ndarray, setpoint_pct: np.ndarray, pos_pct: np.ndarray, window_ms: float = SS_WINDOW_MS
) -> float | None:
    """``|mean(setpoint) - mean(position)|`` [%] over the ticks with ``t > t[-1] -
    window_ms`` (the last 100 ms of the arrays, or all of them if shorter); None if empty."""
    t = np.asarray(t_ms, dtype=np.float64)
    if t.size == 0:
        return None
    sel = t > t[-1] - window_ms
    sp = np.asarray(setpoint_pct, dtype=np.float64)[sel]
    pos = np.asarray(pos_pct, dtype=np.float64)[sel]
    return float(abs(sp.mean() - pos.mean()))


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
    dev = np.abs(sp - sp[0])
    moved = np.flatnonzero(dev > move_pct)
    if moved.size == 0:
        return 0.0
    i = int(moved[0])  # >= 1 because dev[0] == 0
    frac = (move_pct - dev[i - 1]) / (dev[i] - dev[i - 1])
    t_c = t[i - 1] + frac * (t[i] - t[i - 1])
    return float(t[-1] - t_c)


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


def _step_metrics(
    t: np.ndarray,
    sp: np.ndarray,
    pos: np.ndarray,
    evaluated: np.ndarray,
    settle_band_pct: float,
) -> dict[str, float | None]:
    out: dict[str, float | None] = dict.fromkeys(
        (
            "step_from_pct",
            "step_to_pct",
            "step_t_ms",
            "rise_time_ms",
            "overshoot_pct",
            "settling_time_ms",
            "steady_state_error_pct",
        )
    )
    steps = [s for s in detect_steps(sp) if evaluated[s.first]]
    if not steps:
        return out
    all_firsts = [s.first for s in detect_steps(sp)]
    best = max(steps, key=lambda s: abs(s.size_pct))  # max() keeps the earliest on ties
    later = [f for f in all_firsts if f > best.first]
    stop = step_window(best.first, later[0] if later else None, evaluated)
    a = best.first
    # Rise time uses the tick before the step as the interpolation anchor.
    pre = a - 1
    out["step_from_pct"] = best.from_pct
    out["step_to_pct"] = best.to_pct
    out["step_t_ms"] = float(t[a])
    out["rise_time_ms"] = rise_time_ms(t[pre:stop], pos[pre:stop], best.from_pct, best.to_pct)
    out["overshoot_pct"] = overshoot_pct(pos[a:stop], best.from_pct, best.to_pct)
    band = settle_band_pct / 100.0 * abs(best.size_pct)
    out["settling_time_ms"] = settling_time_ms(t[a:stop], sp[a:stop] - pos[a:stop], band)
    out["steady_state_error_pct"] = steady_state_error_pct(t[a:stop], sp[a:stop], pos[a:stop])
    return out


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
    t = _as_1d("t_ms", t_ms)
    n = t.size
    sp = _as_1d("setpoint_pct", setpoint_pct, n)
    pos = _as_1d("pos_pct", pos_pct, n)
    if run_mask is not None:
        rm = np.asarray(run_mask, dtype=bool)
        if rm.shape != (n,):
            raise ValueError(f"run_mask has shape {rm.shape}, expected ({n},)")
    else:
        rm = None
    ev = evaluated_mask(t, rm)

    result: dict[str, float | int | None] = {}
    err = (sp - pos)[ev]
    if err.size:
        result["rms_error_pct"] = float(np.sqrt(np.mean(err**2)))
        result["max_abs_error_pct"] = float(np.max(np.abs(err)))
    else:
        result["rms_error_pct"] = None
        result["max_abs_error_pct"] = None

    result.update(_step_metrics(t, sp, pos, ev, settle_band_pct))
    result["settling_band_pct"] = float(settle_band_pct)

    sticks = stick_times_ms(t, sp, pos, stick_vel_pct_s, stick_move_pct, ev)
    result["max_stick_ms"] = float(max(sticks, default=0.0))
    result["stick_events"] = int(sum(1 for s in sticks if s > STICK_EVENT_MS))
    return result
