"""The winch's metrics from the plant trace, read in chunks (a run of any length holds one).

Tracking (the paper's metric, seed proportional-valve-winch-heave-mpc.txt section V: "the
standard deviation of the error plots between [_] and 80 seconds (to omit any initial
transients)"). The ECU tracks the heave delayed by ``sp_delay_ms`` (calibration, 200 ms), so
the error at tick ``k`` is

    ``err_rev(k) = sp_rev(k - d) - pos_rev(k)``,  ``d = sp_delay_ms / 1 ms`` ticks,

``sp_rev`` the undelayed heave in motor revolutions and ``pos_rev`` the true motor angle (trace
columns, ``SPEC``: positive reels in). It is evaluated on the ticks with the ECU in RUN, ``k >=
d`` and ``t >= t0 + start``, ``start = min(METRIC_START_S, METRIC_START_FRACTION * run length)``
(10 s, or the first 25 % of a run shorter than 40 s; the paper's lower limit was lost, its 80 s
was the end of its records: ours runs to the end of the run).

* ``track_err_std_rev``: population standard deviation of ``err_rev`` [rev] (the paper's
  "+-x revs 68.2 % of the time"); ``track_err_std_cm`` the same in cm of line,
  ``rev * pi * D * 100`` with D the PLANT's drum diameter (the line a revolution really moves;
  the calibration's, then 0.446 m, if no plant parameters are given); ``track_err_max_cm``
  the largest ``|err|``, ``track_err_rms_cm`` its RMS (the mean included) [cm];
  ``metric_window_s`` the first and last evaluated tick [s], ``metric_ticks`` their number.
* Over the whole run: ``max_speed_rps`` (max ``|speed_rps|``), ``max_line_speed_m_s`` (max
  ``|line_speed_m_s|``), ``mean_power_in_w`` (mean pump power ``power_in_w``) and
  ``energy_in_kj`` (its sum times 1 ms).
* ``hysteresis_width_v``: the valve's hysteresis from the run when it is a quasi-static
  voltage ramp (``characterize``), else None: :func:`hysteresis_width_v` on ``corr_v`` (the
  ECU's corrected voltage, the dead band skipped and before the dither) and
  ``speed_rps`` averaged over bins of ticks (at most ``HYST_MAX_SAMPLES`` bins).
* The heave prediction's error (``hil.winch.predict_metrics``): ``predict_err_*``.

The MPC's solver keys (``mpc_iters``, ``mpc_solves``, ``mpc_cost_gap_rel_*``, ...) come from
the solves the ECU's probe recorded, not from the trace: ``hil.winch.mpc_check``.

Values that cannot be computed (no evaluated tick) are None. The paper's results are
``PAPER_PID_STD_CM`` and ``PAPER_MPC_STD_CM`` (experimental, Table II / section V), to print
beside ours.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from canlayer.timebase import TICK_S
from hil.winch.predict_metrics import predict_metrics
from plant_emulator.trace import CHUNK_ROWS, Trace

__all__ = [
    "PAPER_PID_STD_CM",
    "PAPER_MPC_STD_CM",
    "METRIC_START_S",
    "COLUMNS",
    "delay_ticks",
    "metric_start_s",
    "delayed_chunks",
    "hysteresis_width_v",
    "winch_metrics",
]

PAPER_PID_STD_CM = {"testcase": 2.11, "benchmark": 2.4}
"""The paper's experimental PID tracking error std [cm] (section V)."""
PAPER_MPC_STD_CM = {"testcase": 1.67, "benchmark": 1.66}
"""The paper's experimental MPC tracking error std [cm] (section V)."""

METRIC_START_S = 10.0  # the initial transient left out [s] (the ramp-in taper is 5 s)
METRIC_START_FRACTION = 0.25  # ... or this fraction of a shorter run
SP_DELAY_MS_DEFAULT = 200  # the calibration's default sp_delay_ms (REFERENCE 3: 0.2 s preview)
DRUM_DIAMETER_M_DEFAULT = 0.446  # 16 in drum (REFERENCE 3)

COLUMNS = ("t_ms", "sp_rev", "pos_rev", "ecu_state", "speed_rps", "line_speed_m_s",
           "power_in_w", "corr_v")


def delay_ticks(values: Mapping[str, Any]) -> int:
    """The set point's delay in ticks, from the calibration's ``sp_delay_ms``."""
    return round(int(values.get("sp_delay_ms", SP_DELAY_MS_DEFAULT)) * 1e-3 / TICK_S)


def metric_start_s(run_s: float) -> float:
    """Where the evaluated window starts, after the run's start [s]."""
    return min(METRIC_START_S, METRIC_START_FRACTION * run_s)


def _drum_diameter_m(values: Mapping[str, Any], plant: Mapping[str, Any] | None) -> float:
    if plant is not None and "drum_diameter_m" in plant:
        return float(plant["drum_diameter_m"])
    return float(values.get("drum_diameter_m", DRUM_DIAMETER_M_DEFAULT))


def delayed_chunks(trace: Trace, delay: int, columns: Sequence[str] = (),
                   rows: int = CHUNK_ROWS) -> Iterator[dict[str, np.ndarray]]:
    """The trace's chunks of ``columns`` plus ``ref_rev`` (``sp_rev`` delayed by ``delay``
    ticks, NaN for the first ``delay``) and ``err_rev = ref_rev - pos_rev``; the last
    ``delay`` set points are carried from chunk to chunk."""
    cols = tuple(dict.fromkeys(("sp_rev", "pos_rev", *columns)))
    carry = np.full(delay, np.nan)
    for c in trace.chunks(cols, rows=rows):
        joined = np.concatenate((carry, c["sp_rev"].astype(np.float64)))
        ref = joined[: len(c["sp_rev"])]
        carry = joined[len(ref):]
        yield {**c, "ref_rev": ref, "err_rev": ref - c["pos_rev"]}


class _Moments:
    """Count, mean, M2 (Chan et al.'s pairwise merge, stable) and max |x| of chunks."""

    def __init__(self) -> None:
        self.n = 0
        self.mean = 0.0
        self.m2 = 0.0
        self.max_abs = 0.0

    def feed(self, x: np.ndarray) -> None:
        if x.size == 0:
            return
        n_b, mean_b = x.size, float(x.mean())
        m2_b = float(np.sum((x - mean_b) ** 2))
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean += delta * n_b / n
        self.m2 += m2_b + delta**2 * self.n * n_b / n
        self.n = n
        self.max_abs = max(self.max_abs, float(np.max(np.abs(x))))

    @property
    def std(self) -> float | None:
        return math.sqrt(self.m2 / self.n) if self.n else None

    @property
    def rms(self) -> float | None:
        return math.sqrt(self.m2 / self.n + self.mean**2) if self.n else None


class _Bins:
    """Means of ``valve_v`` and ``speed_rps`` over bins of ``rows`` ticks (chunks of whole
    bins), for :func:`hysteresis_width_v` in bounded memory."""

    def __init__(self, rows: int) -> None:
        self.rows = rows
        self.v: list[np.ndarray] = []
        self.s: list[np.ndarray] = []

    def feed(self, valve_v: np.ndarray, speed_rps: np.ndarray) -> None:
        starts = np.arange(0, len(valve_v), self.rows)
        counts = np.diff(np.append(starts, len(valve_v)))
        self.v.append(np.add.reduceat(valve_v.astype(np.float64), starts) / counts)
        self.s.append(np.add.reduceat(speed_rps.astype(np.float64), starts) / counts)

    def width_v(self) -> float | None:
        if not self.v:
            return None
        smooth = max(1, round(HYST_SMOOTH_S / (self.rows * TICK_S)))
        return hysteresis_width_v(np.concatenate(self.v), np.concatenate(self.s), smooth)


HYST_MAX_SAMPLES = 100_000  # bins of a long run's (quasi-static: slow) ramp


def winch_metrics(trace: Trace, values: Mapping[str, Any], states: Mapping[str, int],
                  plant: Mapping[str, Any] | None = None) -> dict:
    """The metrics of the module docstring from the plant ``trace``, the resolved calibration
    ``values`` (``sp_delay_ms``, ``drum_diameter_m``), the state names (``states["RUN"]``) and
    the resolved plant parameters (``drum_diameter_m``; None for the defaults)."""
    n = len(trace)
    d = delay_ticks(values)
    cm_per_rev = math.pi * _drum_diameter_m(values, plant) * 100.0
    bin_rows = max(1, -(-n // HYST_MAX_SAMPLES))
    err, bins = _Moments(), _Bins(bin_rows)
    speed_max = line_max = 0.0
    power_sum = []
    window: list[float] = []
    t0_ms = start_ms = None
    for c in delayed_chunks(trace, d, COLUMNS, rows=bin_rows * max(1, CHUNK_ROWS // bin_rows)):
        t_ms = c["t_ms"].astype(np.float64)
        if t0_ms is None:
            t0_ms = float(t_ms[0])
            start_ms = t0_ms + metric_start_s(n * TICK_S) * 1000.0
        ok = (c["ecu_state"] == states["RUN"]) & (t_ms >= start_ms) & np.isfinite(c["ref_rev"])
        err.feed(c["err_rev"][ok])
        if ok.any():
            window = [window[0] if window else float(t_ms[ok][0]) / 1000.0,
                      float(t_ms[ok][-1]) / 1000.0]
        speed_max = max(speed_max, float(np.max(np.abs(c["speed_rps"]))))
        line_max = max(line_max, float(np.max(np.abs(c["line_speed_m_s"]))))
        power_sum.append(float(np.sum(c["power_in_w"], dtype=np.float64)))
        bins.feed(c["corr_v"], c["speed_rps"])
    std = err.std
    energy_j = math.fsum(power_sum) * TICK_S
    return {
        "track_err_std_rev": std,
        "track_err_std_cm": None if std is None else std * cm_per_rev,
        "track_err_max_cm": err.max_abs * cm_per_rev if err.n else None,
        "track_err_rms_cm": None if err.rms is None else err.rms * cm_per_rev,
        "metric_window_s": window or None,
        "metric_ticks": err.n,
        "sp_delay_ticks": d,
        "max_speed_rps": speed_max if n else None,
        "max_line_speed_m_s": line_max if n else None,
        "mean_power_in_w": energy_j / (n * TICK_S) if n else None,
        "energy_in_kj": energy_j / 1000.0 if n else None,
        "hysteresis_width_v": bins.width_v(),
        **predict_metrics(trace, values, round(metric_start_s(n * TICK_S) / TICK_S),
                          100.0 / cm_per_rev),
    }


# ------------------------------------------------------------------------ valve hysteresis

HYST_SMOOTH_S = 0.05  # moving average before the analysis: removes a >= 20 Hz dither [s]
HYST_SMOOTH_SAMPLES = round(HYST_SMOOTH_S / TICK_S)  # ... at one sample per 1 ms tick
RAMP_MIN_SPAN_V = 2.0  # a ramp covers at least this much voltage
RAMP_MAX_STEP_V = 1.0  # ... never jumps more than this between samples (a closed loop skips
#                        the 2.75 V dead band in one tick; a 0.3 V square dither flips 0.6 V)
RAMP_TURN_FRACTION = 0.1  # a reversal counts once the voltage has come back this x the span
RAMP_MAX_BRANCHES = 8  # more monotone branches than this is not a ramp
RAMP_BRANCH_FRACTION = 0.4  # a branch used spans at least this x the span (a triangle
#                           0 -> +A -> -A -> 0 has two rising branches of half the span each)
SPEED_LEVELS = np.linspace(0.2, 0.8, 13)  # x the largest speed on each side of the dead band


def _smoothed(x: np.ndarray, samples: int) -> np.ndarray:
    """Centred moving average of an odd number of samples, the ends padded with edge values."""
    half = max(0, samples) // 2
    if half == 0:
        return x
    padded = np.pad(x, half, mode="edge")
    return np.convolve(padded, np.ones(2 * half + 1) / (2 * half + 1), mode="valid")


def _branches(v: np.ndarray, turn_v: float) -> list[tuple[int, int, int]] | None:
    """Monotone branches ``(start, stop, +1 rising / -1 falling)`` of ``v``: a reversal is
    taken at the running extreme once ``v`` has come back ``turn_v`` from it (so a dither or
    noise smaller than that is no reversal); None past ``RAMP_MAX_BRANCHES``."""
    away = np.flatnonzero(np.abs(v - v[0]) >= turn_v)
    if away.size == 0:
        return []
    direction = 1 if v[away[0]] > v[0] else -1
    x = v.tolist()  # a Python loop over floats: numpy scalars are slower
    out: list[tuple[int, int, int]] = []
    start = ext = 0
    for i in range(1, len(x)):
        if (x[i] - x[ext]) * direction >= 0.0:
            ext = i
        elif (x[ext] - x[i]) * direction >= turn_v:
            out.append((start, ext + 1, direction))
            if len(out) >= RAMP_MAX_BRANCHES:
                return None
            start, direction = ext, -direction
            seg = v[start:i + 1]
            ext = start + int(np.argmax(seg) if direction > 0 else np.argmin(seg))
    out.append((start, len(x), direction))
    return out


def _crossing_v(v: np.ndarray, s: np.ndarray, branch: tuple[int, int, int],
                level: float) -> float | None:
    """The voltage where speed ``s`` first passes ``level`` along the branch (upwards on a
    rising branch, downwards on a falling one: the speed grows with the voltage), linearly
    interpolated; None if the branch starts past the level or never reaches it."""
    a, b, direction = branch
    past = (s[a:b] >= level) if direction > 0 else (s[a:b] <= level)
    hit = np.flatnonzero(past)
    if hit.size == 0 or hit[0] == 0:
        return None
    i = a + int(hit[0])
    frac = (level - s[i - 1]) / (s[i] - s[i - 1])
    return float(v[i - 1] + frac * (v[i] - v[i - 1]))


def _mean_crossing(v: np.ndarray, s: np.ndarray, branches: list[tuple[int, int, int]],
                   level: float) -> float | None:
    hits = [x for b in branches if (x := _crossing_v(v, s, b, level)) is not None]
    return float(np.mean(hits)) if hits else None


def hysteresis_width_v(valve_v: np.ndarray, speed_rps: np.ndarray,
                       smooth_samples: int = HYST_SMOOTH_SAMPLES) -> float | None:
    """The valve's hysteresis width [V] from a quasi-static voltage ramp, else None.

    Both records (one sample per tick, or bin means) are smoothed by a centred moving average of
    ``smooth_samples`` (removes a dither), split at the voltage's reversals into rising and
    falling branches, and at each speed of ``SPEED_LEVELS`` x the largest speed on each side of
    the dead band (reel-in speed > 0, reel-out < 0) the voltage where the falling branches pass
    it is subtracted from the rising branches' (each the mean over the branches of its kind):
    the width is the mean of those differences (a play of half-width r gives 2r; the lag of the
    speed behind the spool adds twice the ramp rate times the lag: ramp slowly).

    Not a ramp (None): fewer than 10 samples or a non-finite one, a voltage span under
    ``RAMP_MIN_SPAN_V`` or a jump over ``RAMP_MAX_STEP_V`` between samples, more than
    ``RAMP_MAX_BRANCHES`` branches, no rising and falling branch each over
    ``RAMP_BRANCH_FRACTION`` of the span, or no speed level passed by both kinds.
    Raises ValueError for records that are not 1-D of equal length.
    """
    v = np.asarray(valve_v, dtype=np.float64)
    s = np.asarray(speed_rps, dtype=np.float64)
    if v.ndim != 1 or v.shape != s.shape:
        raise ValueError(f"valve_v {v.shape} and speed_rps {s.shape} must be 1-D, equal length")
    if v.size < 10 or not (np.isfinite(v).all() and np.isfinite(s).all()):
        return None
    if np.max(np.abs(np.diff(v))) > RAMP_MAX_STEP_V:
        return None
    v, s = _smoothed(v, smooth_samples), _smoothed(s, smooth_samples)
    span = float(np.ptp(v))
    if span < RAMP_MIN_SPAN_V:
        return None
    branches = _branches(v, RAMP_TURN_FRACTION * span)
    if branches is None:
        return None
    long = [b for b in branches if np.ptp(v[b[0]:b[1]]) >= RAMP_BRANCH_FRACTION * span]
    rising = [b for b in long if b[2] > 0]
    falling = [b for b in long if b[2] < 0]
    if not rising or not falling:
        return None
    widths = []
    hi, lo = float(s.max()), float(s.min())
    peaks = ([hi] if hi > 0.0 else []) + ([lo] if lo < 0.0 else [])
    for peak in peaks:  # the reel-in side (speed > 0), the reel-out side
        for level in SPEED_LEVELS * peak:
            up, down = _mean_crossing(v, s, rising, level), _mean_crossing(v, s, falling, level)
            if up is not None and down is not None:
                widths.append(up - down)
    return float(np.mean(widths)) if widths else None
