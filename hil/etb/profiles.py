"""Throttle setpoint profiles, sampled once per base tick (1 ms, ``canlayer.timebase``).

Every profile is a float64 array of setpoints in percent of throttle travel (0..100 %).
Sample ``k`` is the setpoint for tick ``k``, i.e. for time ``t = k ms``; a run of
``duration_s`` seconds has ``round(duration_s * 1000)`` samples.

Every built-in profile starts with an initial hold of ``HOLD_S`` = 0.3 s (at 10 %, or at
50 % for ``sine`` and ``sweep``) so the ECU can leave INIT and settle before the test
motion begins.  Definitions (``t`` in seconds, ``t0 = 0.3 s``):

``step``
    10 % for ``t < t0``, then 80 % (the largest step of the run is 10 -> 80 %).
``staircase``
    10 % for ``t < t0``; from ``t0`` the level changes every 0.5 s along the cycle
    20, 30, ..., 80, 70, ..., 20, 10 % (14 levels, 7 s), repeated for as long as the run
    lasts.  So it climbs from 10 % to 80 % in steps of 10 % and comes back down to 10 %.
``sine``
    50 % for ``t < t0``, then ``50 + 30 * sin(2*pi * 1 Hz * (t - t0))`` (starts at 50 %,
    no ramp).
``sweep``
    50 % for ``t < t0``, then ``50 + 20 * sin(phase(t))`` with a logarithmic chirp whose
    instantaneous frequency goes from 0.2 Hz at ``t0`` to 10 Hz at the end of the run:
    ``f(tau) = f0 * (f1/f0) ** (tau/T)``, ``phase = 2*pi * f0*T/ln(f1/f0) * ((f1/f0) **
    (tau/T) - 1)`` with ``tau = t - t0`` and ``T = duration - t0``.
``random``
    10 % for ``t < t0``, then seeded random levels drawn uniformly from [15, 85] %, each
    held for a uniformly drawn 0.2-0.6 s; the level sequence (including the initial hold)
    is smoothed by a first-order low-pass with a 20 ms time constant (exact discretisation,
    ``y[k] = u + (y[k-1] - u) * exp(-1 ms / 20 ms)``).  Values stay within [10, 85] %.
``track``
    A seeded synthetic race-track lap throttle trace (piecewise linear, 10 % for
    ``t < t0``): a corner exit ramping to wide-open, then repeated
    straight (wide-open 90-100 % for 1.5-5 s, sometimes with a short lift to 60-80 % for a
    fast kink) -> braking (lift to closed 5-10 % in 60-120 ms, held 0.6-2 s, with 0-3
    downshift blips to 25-45 % lasting ~0.15 s) -> optional mid-corner maintenance
    throttle (15-35 %) -> corner exit (ramp up to wide-open over 0.3-1 s, sometimes via a
    short 50-70 % plateau).  Partial-throttle phases carry a small (~0.5 %) smooth
    seeded foot jitter.  Values stay within [5, 100] %.

``load_profile_csv`` reads a user profile from a CSV file (see its docstring).

All errors are raised as :class:`ProfileError` with a one-line message meant to be
printed to the user as ``error: <message>``.
"""

from __future__ import annotations

import math
import re
import stat
from collections.abc import Callable
from pathlib import Path

import numpy as np

from canlayer.timebase import TICK_S
from hil.setpoints import CHUNK_TICKS, Evaluator, Setpoints  # noqa: F401

__all__ = [
    "PROFILES",
    "ProfileError",
    "HOLD_S",
    "n_ticks",
    "make_profile",
    "load_profile_csv",
    "CSV_HEADER",
]

PROFILES = ("step", "staircase", "sine", "sweep", "random", "track")


HOLD_S = 0.3
"""Initial hold at the start of every built-in profile [s]."""

HOLD_TICKS = round(HOLD_S / TICK_S)

CSV_HEADER = "t_s,setpoint_pct"


class ProfileError(ValueError):
    """Invalid profile request or profile file (one-line, user-facing message)."""


def n_ticks(duration_s: float) -> int:
    """Number of 1 ms ticks in a run of ``duration_s`` seconds: ``round(duration_s*1000)``.

    Raises ProfileError if the duration is not a finite number giving at least one tick.
    """
    try:
        d = float(duration_s)
    except (TypeError, ValueError):
        raise ProfileError(f"duration must be a number of seconds, got {duration_s!r}") from None
    if not math.isfinite(d):
        raise ProfileError(f"duration must be finite, got {duration_s!r}")
    n = round(d / TICK_S)
    if n < 1:
        raise ProfileError(f"duration must be at least 1 ms, got {duration_s!r} s")
    return n


def _with_hold(hold_pct: float, body: Callable[[np.ndarray], np.ndarray]) -> Evaluator:
    """``hold_pct`` for the first HOLD_TICKS ticks, then ``body(tau)`` with ``tau = t - t0`` [s]."""

    def evaluate(ks: np.ndarray) -> np.ndarray:
        out = np.full(ks.shape, float(hold_pct))
        moving = ks >= HOLD_TICKS
        if moving.any():
            out[moving] = body((ks[moving] - HOLD_TICKS) * TICK_S)
        return out

    return evaluate


def _step(n: int, seed: int) -> Evaluator:
    return _with_hold(10.0, lambda tau: np.full(tau.shape, 80.0))


_STAIR_CYCLE = np.array([20, 30, 40, 50, 60, 70, 80, 70, 60, 50, 40, 30, 20, 10], dtype=float)
_STAIR_DWELL_S = 0.5


def _staircase(n: int, seed: int) -> Evaluator:
    def body(tau: np.ndarray) -> np.ndarray:
        ticks = np.rint(tau / TICK_S).astype(np.int64)
        idx = (ticks // round(_STAIR_DWELL_S / TICK_S)) % len(_STAIR_CYCLE)
        return _STAIR_CYCLE[idx]

    return _with_hold(10.0, body)


def _sine(n: int, seed: int) -> Evaluator:
    return _with_hold(50.0, lambda tau: 50.0 + 30.0 * np.sin(2.0 * np.pi * 1.0 * tau))


def log_chirp_phase(tau: np.ndarray, f0_hz: float, f1_hz: float, span_s: float) -> np.ndarray:
    """Phase [rad] of a logarithmic chirp from ``f0_hz`` (tau=0) to ``f1_hz`` (tau=span_s)."""
    if span_s <= 0.0:
        return 2.0 * np.pi * f0_hz * tau
    ratio = f1_hz / f0_hz
    return 2.0 * np.pi * f0_hz * span_s / math.log(ratio) * (ratio ** (tau / span_s) - 1.0)


def _sweep(n: int, seed: int) -> Evaluator:
    span_s = (n - HOLD_TICKS) * TICK_S
    return _with_hold(50.0, lambda tau: 50.0 + 20.0 * np.sin(log_chirp_phase(tau, 0.2, 10.0,
                                                                             span_s)))


def first_order_hold_filter(levels: np.ndarray, tau_s: float, dt_s: float = TICK_S) -> np.ndarray:
    """First-order low-pass (time constant ``tau_s``) of a per-tick input, exact ZOH form.

    ``y[0] = u[0]``, ``y[k] = u[k] + (y[k-1] - u[k]) * exp(-dt/tau)``.  Computed per
    constant segment of ``u`` in closed form, so it is fast for piecewise-constant inputs.
    """
    u = np.asarray(levels, dtype=np.float64)
    starts = np.concatenate(([0], np.flatnonzero(np.diff(u)) + 1)) if u.size else np.zeros(0, int)
    return _Segments(starts, u[starts], tau_s, dt_s, u.size)(np.arange(u.size))


class _Segments:
    """A piecewise-constant input through a first-order low-pass, evaluated at any ticks.

    Segment ``j`` holds ``levels[j]`` from tick ``starts[j]``; the output of its ``i``-th tick
    (i = 1, 2, ...) is ``level + (y0 - level) * decay**i`` with ``y0`` the output at the end of
    the previous segment (``levels[0]`` before the first), the same closed form per segment as
    a pass over the whole run would use, so any chunk is bit-identical to it.
    """

    def __init__(self, starts: np.ndarray, levels: np.ndarray, tau_s: float, dt_s: float,
                 n: int) -> None:
        self.starts = np.asarray(starts, dtype=np.int64)
        self.levels = np.asarray(levels, dtype=np.float64)
        self.decay = math.exp(-dt_s / tau_s)
        ends = np.concatenate((self.starts[1:], [n]))
        y0 = np.empty(len(self.starts))
        y_prev = self.levels[0] if len(self.levels) else 0.0
        for j, (a, b) in enumerate(zip(self.starts, ends, strict=True)):
            y0[j] = y_prev
            level = self.levels[j]
            y_prev = level + (y_prev - level) * self.decay ** float(b - a)
        self.y0 = y0

    def __call__(self, ks: np.ndarray) -> np.ndarray:
        j = np.searchsorted(self.starts, ks, side="right") - 1
        level = self.levels[j]
        i = (ks - self.starts[j] + 1).astype(np.float64)
        return level + (self.y0[j] - level) * self.decay**i


def _random(n: int, seed: int) -> Evaluator:
    rng = np.random.default_rng([seed, 0x5EED_0001])
    starts, levels = [0], [10.0]
    k = HOLD_TICKS
    while k < n:
        dwell = int(rng.integers(200, 601))
        starts.append(k)
        levels.append(rng.uniform(15.0, 85.0))
        k += dwell
    return _Segments(np.array(starts), np.array(levels), 0.020, TICK_S, n)


class _Knots:
    """Piecewise-linear trace builder: a list of (time [s], value [%]) knots."""

    def __init__(self, v0: float) -> None:
        self.t = [0.0]
        self.v = [v0]

    @property
    def now(self) -> float:
        return self.t[-1]

    def hold(self, dt: float) -> None:
        self.ramp(dt, self.v[-1])

    def ramp(self, dt: float, value: float) -> None:
        self.t.append(self.t[-1] + max(dt, 1e-3))
        self.v.append(float(value))


def _track_knots(rng: np.random.Generator, end_s: float) -> _Knots:
    """Knots of a synthetic lap: corner exit, then straight/brake/corner/exit cycles."""
    k = _Knots(10.0)
    k.hold(HOLD_S)
    # Pit/corner exit from the initial 10 % hold.
    k.ramp(rng.uniform(0.3, 1.0), rng.uniform(90.0, 100.0))
    while k.now < end_s:
        wot = k.v[-1]  # wide-open level reached at the end of the corner exit
        straight = rng.uniform(1.5, 5.0)
        if rng.random() < 0.25:  # fast kink: short partial lift mid-straight
            k.hold(straight * rng.uniform(0.3, 0.7))
            k.ramp(rng.uniform(0.08, 0.15), rng.uniform(60.0, 80.0))
            k.hold(rng.uniform(0.1, 0.3))
            k.ramp(rng.uniform(0.15, 0.3), wot)
            k.hold(straight * 0.3)
        else:
            k.hold(straight)
        # Braking: lift to closed, with downshift blips.
        closed = rng.uniform(5.0, 10.0)
        k.ramp(rng.uniform(0.06, 0.12), closed)
        brake = rng.uniform(0.6, 2.0)
        n_blips = int(rng.integers(0, 4))
        used = 0.0
        for _ in range(n_blips):
            gap = rng.uniform(0.15, 0.35)
            if used + gap + 0.2 > brake:
                break
            k.hold(gap)
            k.ramp(0.04, rng.uniform(25.0, 45.0))
            k.hold(rng.uniform(0.04, 0.08))
            k.ramp(0.05, closed)
            used += gap + 0.15
        k.hold(max(brake - used, 0.1))
        # Optional maintenance throttle through the corner apex.
        if rng.random() < 0.7:
            k.ramp(rng.uniform(0.2, 0.4), rng.uniform(15.0, 35.0))
            k.hold(rng.uniform(0.3, 1.2))
        # Corner exit: ramp to wide-open, sometimes via a short partial plateau.
        exit_s = rng.uniform(0.3, 1.0)
        if rng.random() < 0.4:
            k.ramp(exit_s * 0.5, rng.uniform(50.0, 70.0))
            k.hold(rng.uniform(0.1, 0.3))
            k.ramp(exit_s * 0.5, rng.uniform(90.0, 100.0))
        else:
            k.ramp(exit_s, rng.uniform(90.0, 100.0))
    return k


def _track(n: int, seed: int) -> Evaluator:
    rng = np.random.default_rng([seed, 0x5EED_0002])
    t_last = (n - 1) * TICK_S
    knots = _track_knots(rng, t_last + TICK_S)
    # Smooth foot jitter (~0.5 %) on partial throttle only, knots every 50 ms.
    jt = np.arange(0.0, t_last + 0.1, 0.05)
    jitter_rng = np.random.default_rng([seed, 0x5EED_0003])  # independent of the duration
    jv = jitter_rng.normal(0.0, 0.5, jt.size)

    def evaluate(ks: np.ndarray) -> np.ndarray:
        t = ks * TICK_S
        base = np.interp(t, knots.t, knots.v)
        jitter = np.interp(t, jt, jv)
        partial = np.clip((base - 12.0) / 5.0, 0.0, 1.0) * np.clip((88.0 - base) / 5.0, 0.0, 1.0)
        out = base + jitter * partial
        out[ks < HOLD_TICKS] = 10.0
        return np.clip(out, 0.0, 100.0)

    return evaluate


_MAKERS: dict[str, Callable[[int, int], Evaluator]] = {
    "step": _step,
    "staircase": _staircase,
    "sine": _sine,
    "sweep": _sweep,
    "random": _random,
    "track": _track,
}

def _seed(seed: object) -> int:
    try:
        seed_i = int(seed)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise ProfileError(f"seed must be an integer, got {seed!r}") from None
    if seed_i < 0:
        raise ProfileError(f"seed must be >= 0, got {seed_i}")
    return seed_i


def profile_setpoints(name: str, duration_s: float, seed: int = 0) -> Setpoints:
    """The setpoints of profile ``name`` (one of PROFILES), generated in chunks."""
    if name not in _MAKERS:
        raise ProfileError(f"unknown profile {name!r} (choose from {', '.join(PROFILES)})")
    n = n_ticks(duration_s)
    return Setpoints(_MAKERS[name](n, _seed(seed)), n)


def make_profile(name: str, duration_s: float, seed: int = 0) -> np.ndarray:
    """Setpoint profile ``name`` (one of PROFILES) for a run of ``duration_s`` seconds.

    Returns a float64 array of ``round(duration_s * 1000)`` setpoints in % (0..100), sample
    ``k`` for tick ``k`` (t = k ms).  ``seed`` only affects ``random`` and ``track``; the
    same (name, duration, seed) always gives the same array.  See the module docstring
    for the definitions.
    """
    return profile_setpoints(name, duration_s, seed).array()


CSV_MAX_BYTES = 16 << 20  # a profile is points, not samples: 16 MiB is ~1M rows
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf(?:inity)?|nan)",
                     re.IGNORECASE)  # non-finite words parse, to be refused as not finite


def _parse_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse and validate a ``t_s,setpoint_pct`` file; returns (times [s], setpoints [%]).

    The read is bounded: a regular file of at most ``CSV_MAX_BYTES`` (so ``/dev/zero`` or a
    FIFO is refused, never read forever); numbers are plain decimals (``1e3`` yes, ``1_0`` and
    ``0x10`` no, though Python's ``float`` takes ``1_0``)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such file") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ProfileError(f"{path}: is a directory, not a CSV file")
    if not stat.S_ISREG(st.st_mode):
        raise ProfileError(f"{path}: not a regular file (a device, FIFO or socket)")
    if st.st_size > CSV_MAX_BYTES:
        raise ProfileError(f"{path}: {st.st_size} bytes, more than the {CSV_MAX_BYTES} allowed")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ProfileError(f"{path}: is a directory, not a CSV file") from None
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    lines = text.splitlines()
    if not any(line.strip() for line in lines):
        raise ProfileError(f"{path}: empty file (expected header '{CSV_HEADER}')")
    header = lines[0].strip()
    if header.replace(" ", "") != CSV_HEADER:
        shown = header if len(header) <= 60 else header[:57] + "..."
        raise ProfileError(f"{path}:1: header must be '{CSV_HEADER}', got '{shown}'")
    times: list[float] = []
    values: list[float] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line:
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 2:
            raise ProfileError(f"{path}:{lineno}: expected 2 fields, got {len(fields)}")
        parsed: list[float] = []
        for name, field in zip(("t_s", "setpoint_pct"), fields, strict=True):
            try:
                if not _NUMBER.fullmatch(field):
                    raise ValueError(field)
                x = float(field)
            except ValueError:
                raise ProfileError(f"{path}:{lineno}: {name} is not a number: '{field}'") from None
            if not math.isfinite(x):
                raise ProfileError(f"{path}:{lineno}: {name} must be finite, got '{field}'")
            parsed.append(x)
        t, sp = parsed
        if t < 0.0:
            raise ProfileError(f"{path}:{lineno}: time must be >= 0, got {t:g}")
        if times and t <= times[-1]:
            raise ProfileError(
                f"{path}:{lineno}: time must increase strictly, got {t:g} after {times[-1]:g}"
            )
        if not 0.0 <= sp <= 100.0:
            raise ProfileError(f"{path}:{lineno}: setpoint must be in [0, 100] %, got {sp:g}")
        times.append(t)
        values.append(sp)
    if not times:
        raise ProfileError(f"{path}: no data rows after the header")
    return np.array(times), np.array(values)


def load_profile_csv(path: str | Path, duration_s: float) -> np.ndarray:
    """Load a user setpoint profile from a CSV file and sample it per 1 ms tick.

    File format: first line exactly ``t_s,setpoint_pct``; then one row per point
    ``<time s>,<setpoint %>`` (floats; blank lines are ignored), times >= 0 and strictly
    increasing, setpoints in [0, 100] %.  The setpoint at tick ``k`` (t = k ms) is the
    linear interpolation between the surrounding points; before the first point the first
    value is held, after the last point the last value.  Returns a float64 array of
    ``round(duration_s * 1000)`` samples.

    Raises ProfileError (one line, ``<file>:<line>: ...``) for a missing or empty file,
    wrong header, wrong number of fields, non-numeric or non-finite field, negative or
    non-increasing time, or setpoint out of range.
    """
    return csv_setpoints(path, duration_s).array()


def csv_setpoints(path: str | Path, duration_s: float) -> Setpoints:
    """:func:`load_profile_csv` as chunked setpoints (the points are read once, bounded)."""
    n = n_ticks(duration_s)
    ts, vs = _parse_csv(Path(path))
    return Setpoints(lambda ks: np.interp(ks * TICK_S, ts, vs).astype(np.float64), n)
