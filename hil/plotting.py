"""What every target's run plot shares (``hil/<t>/plot.py``): the figure size, drawing a long
trace from per-bin minimum/maximum envelopes read in chunks, stroking them in pieces, and the
time spans of a state. A run of any length is drawn in bounded memory this way."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection

FIG_SIZE_IN = (16.0, 10.0)
FIG_DPI = 100  # 1600 x 1000 px
MAX_POINTS = 20_000  # ticks up to which every tick is drawn
ENVELOPE_BINS = 2 * round(FIG_SIZE_IN[0] * FIG_DPI)  # a longer run: 2 bins per pixel column
PIECE_POINTS = 200  # an envelope is stroked in pieces of this many points


def bin_rows_for(n_rows: int) -> int:
    """Ticks per bin: 1 (every tick drawn) up to ``MAX_POINTS`` ticks, else as many as make
    at most ``ENVELOPE_BINS`` bins."""
    return 1 if n_rows <= MAX_POINTS else -(-n_rows // ENVELOPE_BINS)


def envelope_indices(y: np.ndarray, bin_rows: int) -> np.ndarray:
    """The samples that draw ``y`` in bins of ``bin_rows``: each bin's minimum and maximum in
    the order they occur (every sample if ``bin_rows`` is 1), so a one-tick peak still shows
    and every point drawn is a real sample."""
    if bin_rows == 1:
        return np.arange(len(y))
    pad = (-len(y)) % bin_rows  # edge padding: argmin/argmax pick the first equal, a real one
    bins = np.pad(y, (0, pad), mode="edge").reshape(-1, bin_rows)
    lo, hi = bins.argmin(axis=1), bins.argmax(axis=1)
    first = np.arange(len(bins)) * bin_rows
    return np.column_stack((first + np.minimum(lo, hi), first + np.maximum(lo, hi))).ravel()


def any_per_bin(flags: np.ndarray, bin_rows: int) -> np.ndarray:
    """Whether any tick of each bin of ``bin_rows`` is flagged (a short LIMP still shows)."""
    pad = (-len(flags)) % bin_rows
    return np.pad(flags, (0, pad)).reshape(-1, bin_rows).any(axis=1)


def spans(t_s: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """Time spans ``(start, end)`` [s] of the runs of ``on``: a span covers its ticks from the
    first tick's time to the time of the tick after the last one (or the last tick's time plus
    one tick spacing at the end of the trace)."""
    t = np.asarray(t_s, dtype=np.float64)
    on = np.asarray(on, dtype=bool)
    if t.size == 0 or not on.any():
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.001
    d = np.diff(np.concatenate(([0], on.astype(np.int8), [0])))
    t_end = np.concatenate((t, [t[-1] + dt]))
    return [(float(t[a]), float(t_end[b]))
            for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True)]


def joined(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def draw_line(ax: Axes, t_s: np.ndarray, y: np.ndarray, bin_rows: int, label: str,
              **style: Any) -> None:
    """One line: every tick as one line (a short run), or the envelope as a line through each
    bin's extremes stroked in pieces: Agg holds the cells of the path it strokes, and a line
    zigzagging over the whole panel in each of thousands of bins would take tens of MB as one
    path (a long run's memory), while the pieces of one collection are stroked one by one."""
    if bin_rows == 1:
        ax.plot(t_s, y, label=label, **style)
        return
    ax.plot([], [], label=label, **style)  # the legend's entry, a line as for a short run
    xy = np.column_stack((t_s, y))
    pieces = [xy[i:i + PIECE_POINTS + 1] for i in range(0, max(len(xy) - 1, 1), PIECE_POINTS)]
    ax.add_collection(LineCollection(pieces, colors=style["color"], linewidths=style["lw"],
                                     linestyles=style.get("ls", "-"),
                                     alpha=style.get("alpha")))
    ax.autoscale_view()
