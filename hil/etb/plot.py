"""PNG plots of a HIL run (matplotlib Agg canvas; no display needed).

``plot_run`` draws one run's per-tick trace as four stacked panels sharing the time axis
[s]: (1) setpoint, TPS1, TPS2 and true plate position [%]; (2) motor current [A];
(3) H-bridge duty [-1..1]; (4) the ECU's online friction and preload estimates against the
plant's true values [A].  Periods with the ECU in LIMP are shaded light red on every
panel.  It uses a private ``FigureCanvasAgg`` rather than pyplot, so it never changes the
global matplotlib backend and is safe to call from any thread or process.

The trace is read in chunks and a long run drawn from per-bin minimum/maximum envelopes
(:func:`decimated`), stroked in pieces: the plot of a run of any length takes bounded memory.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from hil.plotting import (
    FIG_DPI,
    FIG_SIZE_IN,
    any_per_bin,
    bin_rows_for,
    draw_line,
    envelope_indices,
    joined,
    spans,
)
from plant_emulator.trace import CHUNK_ROWS, Trace

__all__ = ["TRACE_KEYS", "state_spans", "decimated", "plot_run"]

TRACE_KEYS = (
    "t_ms",
    "setpoint_pct",
    "pos_pct",
    "tps1_pct",
    "tps2_pct",
    "i_motor_a",
    "duty",
    "fc_est_a",
    "ic_est_a",
    "fc_true_a",
    "preload_true_a",
    "ecu_state",
)

LIMP_COLOR = "#ff9999"
LIMP_ALPHA = 0.35


def state_spans(t_s: np.ndarray, state: np.ndarray, value: int) -> list[tuple[float, float]]:
    """Time spans ``(start, end)`` [s] where ``state == value`` (``hil.plotting.spans``)."""
    return spans(t_s, np.asarray(state) == value)


LINE_KEYS = TRACE_KEYS[1:-1]  # drawn against t_ms; ecu_state shades the LIMP spans


@dataclass(frozen=True)
class Decimated:
    """What is drawn of a trace: each line's samples ``(t_s, y)`` (every tick, or each bin's
    extremes), the LIMP spans [s], and the first and last tick times ``t_ends_s`` [s] (empty
    without a tick)."""

    bin_rows: int
    lines: dict[str, tuple[np.ndarray, np.ndarray]]
    limp_spans: list[tuple[float, float]]
    t_ends_s: tuple[float, ...]


def decimated(trace: Trace, limp: int) -> Decimated:
    """:class:`Decimated` of ``trace``, read in chunks of whole bins: a run of any length holds
    one chunk and at most ``MAX_POINTS`` samples a line."""
    bin_rows = bin_rows_for(len(trace))
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("bin_t_s", "limp", *LINE_KEYS)}
    times: dict[str, list[np.ndarray]] = {k: [] for k in LINE_KEYS}
    t_ends_s: tuple[float, ...] = ()
    for c in trace.chunks(TRACE_KEYS, rows=bin_rows * max(1, CHUNK_ROWS // bin_rows)):
        t_s = c["t_ms"].astype(np.float64) / 1000.0
        t_ends_s = (t_ends_s[0] if t_ends_s else float(t_s[0]), float(t_s[-1]))
        parts["bin_t_s"].append(t_s[::bin_rows].copy())  # a copy: a view keeps the chunk
        parts["limp"].append(any_per_bin(c["ecu_state"] == limp, bin_rows))
        for k in LINE_KEYS:
            idx = envelope_indices(c[k], bin_rows)
            times[k].append(t_s[idx])
            parts[k].append(c[k][idx])
    cols = {k: joined(v) for k, v in parts.items()}
    lines = {k: (joined(times[k]), cols[k]) for k in LINE_KEYS}
    return Decimated(bin_rows, lines, state_spans(cols["bin_t_s"], cols["limp"], True),
                     t_ends_s)


def _draw(ax: Axes, d: Decimated, key: str, label: str, **style: Any) -> None:
    draw_line(ax, *d.lines[key], d.bin_rows, label, **style)


def plot_run(trace: Trace, out_png: Path, title: str,
             states: Mapping[str, int]) -> None:
    """Write a 1600x1000 px PNG of one run to ``out_png`` (parent directories created).

    ``trace`` (a :class:`~plant_emulator.trace.Trace`, read in chunks) holds the per-tick
    columns ``t_ms`` [ms], ``setpoint_pct``, ``pos_pct`` (true plate position), ``tps1_pct``,
    ``tps2_pct`` [%], ``i_motor_a`` [A], ``duty`` [-1..1] and ``ecu_state``; ``states`` names
    the state values (the DBC's value table of ``EcuState``: ``{"LIMP": 2, ...}``).  Up to
    ``MAX_POINTS`` ticks every tick is drawn; a longer run is drawn as per-bin minimum/maximum
    envelopes (``ENVELOPE_BINS`` bins, two per pixel column), a bin shaded if any of its
    ticks is in LIMP: the plot of a run of any length is made in bounded memory.  Raises
    ValueError if a key is missing.
    """
    missing = [k for k in TRACE_KEYS if k not in trace]
    if missing:
        raise ValueError(f"trace is missing keys: {', '.join(missing)}")
    d = decimated(trace, states["LIMP"])

    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax_pos, ax_cur, ax_duty, ax_est = fig.subplots(
        4, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.4, 1.4, 1.4]}
    )
    fig.suptitle(title, fontsize=15)

    _draw(ax_pos, d, "setpoint_pct", "setpoint", color="black", lw=1.6, ls="--")
    _draw(ax_pos, d, "tps1_pct", "TPS1", color="tab:blue", lw=1.0, alpha=0.8)
    _draw(ax_pos, d, "tps2_pct", "TPS2", color="tab:orange", lw=1.0, alpha=0.8)
    _draw(ax_pos, d, "pos_pct", "true position", color="tab:green", lw=1.6)
    ax_pos.set_ylabel("throttle [% travel]", fontsize=12)
    ax_pos.set_ylim(-3, 103)

    _draw(ax_cur, d, "i_motor_a", "motor current", color="tab:red", lw=1.0)
    ax_cur.axhline(0.0, color="0.5", lw=0.6)
    ax_cur.set_ylabel("motor current [A]", fontsize=12)

    _draw(ax_duty, d, "duty", "duty", color="tab:purple", lw=1.0)
    ax_duty.axhline(0.0, color="0.5", lw=0.6)
    ax_duty.set_ylabel("duty [-1..1]", fontsize=12)
    ax_duty.set_ylim(-1.1, 1.1)

    # the ECU's online estimates (ETB_ADAPT) against the plant's true values (seed Figs. 11-14)
    _draw(ax_est, d, "fc_true_a", "true Fc", color="tab:blue", lw=1.0, ls="--")
    _draw(ax_est, d, "fc_est_a", "estimated Fc", color="tab:blue", lw=1.6)
    _draw(ax_est, d, "preload_true_a", "true preload Ic", color="tab:brown", lw=1.0, ls="--")
    _draw(ax_est, d, "ic_est_a", "estimated Ic", color="tab:brown", lw=1.6)
    ax_est.set_ylabel("friction, preload [A]", fontsize=12)
    ax_est.autoscale_view()
    ax_est.set_ylim(bottom=0.0)
    ax_est.set_xlabel("time [s]", fontsize=12)

    for ax in (ax_pos, ax_cur, ax_duty, ax_est):
        for a, b in d.limp_spans:
            ax.axvspan(a, b, color=LIMP_COLOR, alpha=LIMP_ALPHA, lw=0)
        ax.grid(True, alpha=0.35)
        ax.tick_params(labelsize=11)
        handles, _ = ax.get_legend_handles_labels()
        if d.limp_spans:
            handles.append(Patch(color=LIMP_COLOR, alpha=LIMP_ALPHA, label="ECU LIMP"))
        # Legends sit in a row just above each panel so they never hide the traces.
        ax.legend(
            handles=handles,
            loc="lower right",
            bbox_to_anchor=(1.0, 1.0),
            ncol=len(handles),
            fontsize=10,
            frameon=False,
            borderaxespad=0.2,
        )
    if d.t_ends_s:
        t0, t1 = d.t_ends_s
        ax_est.set_xlim(t0, t1 if t1 > t0 else t0 + 0.001)

    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=FIG_DPI)
