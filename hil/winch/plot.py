"""PNG plot of a winch run, after the paper's Figs. 6 and 7 (matplotlib Agg canvas, no display).

``plot_run`` draws three panels sharing the time axis [s]: (1) the reference (the heave in
motor revolutions delayed by the ECU's ``sp_delay_ms``, what the loop tracks) and the motor's
response [rev], with a right axis in metres of heave (``m = rev * pi * 0.446``, the paper's
16 in drum); (2) the tracking error ``reference - response`` [rev], right axis [cm];
(3) the valve control voltage [V] with the valve's dead band (4.37..7.12 V) marked. The ECU's
INIT (grey) and LIMP (red) periods are shaded on every panel. A private ``FigureCanvasAgg``
rather than pyplot: the global backend is never changed.

The trace is read in chunks and a long run drawn from per-bin minimum/maximum envelopes stroked
in pieces (as ``hil.etb.plot``, whose small helpers are repeated here so that one target's plot
does not import the other target): a run of any length is drawn in bounded memory.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from hil.winch.metrics import SP_DELAY_MS_DEFAULT, delay_ticks, delayed_chunks
from plant_emulator.trace import CHUNK_ROWS, Trace

__all__ = ["TRACE_KEYS", "M_PER_REV", "decimated", "plot_run"]

TRACE_KEYS = ("t_ms", "sp_rev", "pos_rev", "valve_v", "ecu_state")
LINE_KEYS = ("ref_rev", "pos_rev", "err_rev", "valve_v")

M_PER_REV = math.pi * 0.446  # the paper's right axis: 16 in (0.446 m) drum [m/rev]
DEAD_BAND_V = (4.37, 7.12)  # the paper's valve dead band (REFERENCE 3) [V]
SHADES = {"INIT": ("0.6", 0.25), "LIMP": ("#ff9999", 0.35)}  # state: (colour, alpha)
FIG_SIZE_IN = (16.0, 10.0)
FIG_DPI = 100  # 1600 x 1000 px
MAX_POINTS = 20_000  # ticks up to which every tick is drawn
ENVELOPE_BINS = 2 * round(FIG_SIZE_IN[0] * FIG_DPI)  # a longer run: 2 bins per pixel column
PIECE_POINTS = 200  # an envelope is stroked in pieces of this many points


def bin_rows_for(n_rows: int) -> int:
    """Ticks per bin: 1 up to ``MAX_POINTS`` ticks, else as many as make ``ENVELOPE_BINS``."""
    return 1 if n_rows <= MAX_POINTS else -(-n_rows // ENVELOPE_BINS)


def envelope_indices(y: np.ndarray, bin_rows: int) -> np.ndarray:
    """Each bin's minimum and maximum sample in time order (every sample for 1-tick bins)."""
    if bin_rows == 1:
        return np.arange(len(y))
    pad = (-len(y)) % bin_rows
    bins = np.pad(y, (0, pad), mode="edge").reshape(-1, bin_rows)
    lo, hi = bins.argmin(axis=1), bins.argmax(axis=1)
    first = np.arange(len(bins)) * bin_rows
    return np.column_stack((first + np.minimum(lo, hi), first + np.maximum(lo, hi))).ravel()


def any_per_bin(flags: np.ndarray, bin_rows: int) -> np.ndarray:
    pad = (-len(flags)) % bin_rows
    return np.pad(flags, (0, pad)).reshape(-1, bin_rows).any(axis=1)


def spans(t_s: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """``(start, end)`` [s] of the runs of ``on``, each to the next sample's time."""
    if t_s.size == 0 or not on.any():
        return []
    dt = float(np.median(np.diff(t_s))) if t_s.size > 1 else 0.001
    d = np.diff(np.concatenate(([0], on.astype(np.int8), [0])))
    t_end = np.concatenate((t_s, [t_s[-1] + dt]))
    return [(float(t_s[a]), float(t_end[b]))
            for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True)]


@dataclass(frozen=True)
class Decimated:
    """What is drawn: each line's ``(t_s, y)`` samples, the shaded ``(state, start, end)``
    spans and the first and last tick times (empty without a tick)."""

    bin_rows: int
    lines: dict[str, tuple[np.ndarray, np.ndarray]]
    shaded: list[tuple[str, float, float]]
    t_ends_s: tuple[float, ...]


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def decimated(trace: Trace, states: Mapping[str, int], delay_ticks: int) -> Decimated:
    """:class:`Decimated` of ``trace`` read in chunks of whole bins."""
    bin_rows = bin_rows_for(len(trace))
    shade = [s for s in SHADES if s in states]
    ys: dict[str, list[np.ndarray]] = {k: [] for k in LINE_KEYS}
    ts: dict[str, list[np.ndarray]] = {k: [] for k in LINE_KEYS}
    bin_t: list[np.ndarray] = []
    flags: dict[str, list[np.ndarray]] = {s: [] for s in shade}
    t_ends: tuple[float, ...] = ()
    rows = bin_rows * max(1, CHUNK_ROWS // bin_rows)
    for c in delayed_chunks(trace, delay_ticks, TRACE_KEYS, rows=rows):
        t_s = c["t_ms"].astype(np.float64) / 1000.0
        t_ends = (t_ends[0] if t_ends else float(t_s[0]), float(t_s[-1]))
        bin_t.append(t_s[::bin_rows].copy())
        for s in shade:
            flags[s].append(any_per_bin(c["ecu_state"] == states[s], bin_rows))
        for k in LINE_KEYS:
            idx = envelope_indices(c[k], bin_rows)
            ts[k].append(t_s[idx])
            ys[k].append(c[k][idx].astype(np.float64))
    lines = {k: (_joined(ts[k]), _joined(ys[k])) for k in LINE_KEYS}
    t_bins = _joined(bin_t)
    shaded = [(s, a, b) for s in shade for a, b in spans(t_bins, _joined(flags[s]).astype(bool))]
    return Decimated(bin_rows, lines, shaded, t_ends)


def _draw(ax: Axes, d: Decimated, key: str, label: str, **style: Any) -> None:
    """One line: every tick (a short run), or the envelope stroked in pieces (Agg holds the
    cells of a path it strokes: one zigzag over thousands of bins would take tens of MB)."""
    t_s, y = d.lines[key]
    if d.bin_rows == 1:
        ax.plot(t_s, y, label=label, **style)
        return
    ax.plot([], [], label=label, **style)  # the legend's entry
    xy = np.column_stack((t_s, y))
    pieces = [xy[i:i + PIECE_POINTS + 1] for i in range(0, max(len(xy) - 1, 1), PIECE_POINTS)]
    ax.add_collection(LineCollection(pieces, colors=style["color"], linewidths=style["lw"],
                                     linestyles=style.get("ls", "-")))
    ax.autoscale_view()


def _finish(ax: Axes, d: Decimated) -> None:
    """Shading, grid and a legend row above the panel (never over the traces)."""
    for state, a, b in d.shaded:
        colour, alpha = SHADES[state]
        ax.axvspan(a, b, color=colour, alpha=alpha, lw=0)
    ax.grid(True, alpha=0.35)
    ax.tick_params(labelsize=11)
    handles, _ = ax.get_legend_handles_labels()
    for state in dict.fromkeys(s for s, _, _ in d.shaded):
        colour, alpha = SHADES[state]
        handles.append(Patch(color=colour, alpha=alpha, label=f"ECU {state}"))
    ax.legend(handles=handles, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=len(handles),
              fontsize=10, frameon=False, borderaxespad=0.2)


def plot_run(trace: Trace, out_png: Path, title: str, states: Mapping[str, int],
             sp_delay_ms: int = SP_DELAY_MS_DEFAULT) -> None:
    """Write a 1600x1000 px PNG of one run to ``out_png`` (parent directories created).

    ``trace`` (read in chunks) holds ``t_ms``, ``sp_rev`` (undelayed heave in rev),
    ``pos_rev``, ``valve_v`` and ``ecu_state``; ``states`` names the state values (the DBC's
    ``EcuState`` table); ``sp_delay_ms`` is the ECU's set point delay (calibration
    ``sp_delay_ms``), by which the reference drawn is ``sp_rev`` shifted. ValueError if a
    column is missing.
    """
    missing = [k for k in TRACE_KEYS if k not in trace]
    if missing:
        raise ValueError(f"trace is missing keys: {', '.join(missing)}")
    d = decimated(trace, states, delay_ticks({"sp_delay_ms": sp_delay_ms}))
    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax_pos, ax_err, ax_v = fig.subplots(3, 1, sharex=True,
                                        gridspec_kw={"height_ratios": [3, 1.6, 1.4]})
    fig.suptitle(title, fontsize=15)

    _draw(ax_pos, d, "ref_rev", f"reference (heave delayed {sp_delay_ms} ms)", color="black",
          lw=1.6)
    _draw(ax_pos, d, "pos_rev", "response (motor angle)", color="tab:red", lw=1.2, ls="--")
    ax_pos.set_ylabel("ang. pos. [rev]", fontsize=12)
    ax_pos.secondary_yaxis("right", functions=(lambda r: r * M_PER_REV,
                                               lambda m: m / M_PER_REV)).set_ylabel(
        "heave [m]", fontsize=12)

    _draw(ax_err, d, "err_rev", "error = reference - response", color="tab:blue", lw=1.0)
    ax_err.axhline(0.0, color="0.5", lw=0.6)
    ax_err.set_ylabel("error [rev]", fontsize=12)
    ax_err.secondary_yaxis("right", functions=(lambda r: r * M_PER_REV * 100.0,
                                               lambda cm: cm / (M_PER_REV * 100.0))).set_ylabel(
        "error [cm]", fontsize=12)

    _draw(ax_v, d, "valve_v", "valve voltage", color="tab:purple", lw=1.0)
    for i, v in enumerate(DEAD_BAND_V):
        ax_v.axhline(v, color="0.4", lw=0.8, ls=":", label="dead band" if i == 0 else None)
    ax_v.set_ylabel("valve [V]", fontsize=12)
    ax_v.set_xlabel("time [s]", fontsize=12)

    for ax in (ax_pos, ax_err, ax_v):
        _finish(ax, d)
    if d.t_ends_s:
        t0, t1 = d.t_ends_s
        ax_v.set_xlim(t0, t1 if t1 > t0 else t0 + 0.001)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=FIG_DPI)
