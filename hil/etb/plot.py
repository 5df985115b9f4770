"""PNG plots of a HIL run (matplotlib Agg canvas; no display needed).

``plot_run`` draws one run's per-tick trace as three stacked panels sharing the time axis
[s]: (1) setpoint, TPS1, TPS2 and true plate position [%]; (2) motor current [A];
(3) H-bridge duty [-1..1].  Periods with the ECU in LIMP are shaded light red on every
panel.  It uses a private ``FigureCanvasAgg`` rather than pyplot, so it never changes the
global matplotlib backend and is safe to call from any thread or process.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

__all__ = ["TRACE_KEYS", "state_spans", "plot_run"]

TRACE_KEYS = (
    "t_ms",
    "setpoint_pct",
    "pos_pct",
    "tps1_pct",
    "tps2_pct",
    "i_motor_a",
    "duty",
    "ecu_state",
)

LIMP_COLOR = "#ff9999"
LIMP_ALPHA = 0.35
FIG_SIZE_IN = (16.0, 10.0)
FIG_DPI = 100  # 1600 x 1000 px


def state_spans(t_s: np.ndarray, state: np.ndarray, value: int) -> list[tuple[float, float]]:
    """Time spans ``(start, end)`` [s] where ``state == value``.

    A span covers its ticks from the first tick's time to the time of the tick after the
    last one (or the last tick's time plus one tick spacing at the end of the trace).
    """
    t = np.asarray(t_s, dtype=np.float64)
    on = np.asarray(state) == value
    if t.size == 0 or not on.any():
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.001
    d = np.diff(np.concatenate(([0], on.astype(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1)  # exclusive
    t_end = np.concatenate((t, [t[-1] + dt]))
    return [(float(t[a]), float(t_end[b])) for a, b in zip(starts, stops, strict=True)]


def _check_trace(trace: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    missing = [k for k in TRACE_KEYS if k not in trace]
    if missing:
        raise ValueError(f"trace is missing keys: {', '.join(missing)}")
    n = np.asarray(trace["t_ms"]).shape
    arrays = {}
    for k in TRACE_KEYS:  # one column at a time, decimated: a long run's trace is never held
        a = np.asarray(trace[k])
        if a.shape != n or a.ndim != 1:
            raise ValueError(f"trace arrays must be 1-D of equal length {n}; bad: {k}")
        arrays[k] = decimate(a, k == "ecu_state")
    return arrays


MAX_POINTS = 20_000  # per line: the figure is 1600 px wide


def decimate(a: np.ndarray, states: bool = False) -> np.ndarray:
    """At most ``MAX_POINTS`` samples: every ``step``-th sample, but the ECU state keeps the
    worst (highest, LIMP) state of each block so that a short LIMP still shows."""
    step = -(-len(a) // MAX_POINTS)
    if step <= 1:
        return a
    if not states:
        return a[::step].copy()
    pad = (-len(a)) % step
    blocks = np.concatenate((a, np.full(pad, a[-1]))).reshape(-1, step)
    return blocks.max(axis=1)


def plot_run(trace: Mapping[str, np.ndarray], out_png: Path, title: str,
             states: Mapping[str, int]) -> None:
    """Write a 1600x1000 px PNG of one run to ``out_png`` (parent directories created).

    ``trace`` holds per-tick arrays of equal length: ``t_ms`` [ms], ``setpoint_pct``,
    ``pos_pct`` (true plate position), ``tps1_pct``, ``tps2_pct`` [%], ``i_motor_a`` [A],
    ``duty`` [-1..1] and ``ecu_state``; ``states`` names the state values (the DBC's value
    table of ``EcuState``: ``{"LIMP": 2, ...}``).  Raises ValueError if a key is missing or the
    arrays differ in length.
    """
    tr = _check_trace(trace)
    t_s = tr["t_ms"].astype(np.float64) / 1000.0

    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax_pos, ax_cur, ax_duty = fig.subplots(
        3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.4, 1.4]}
    )
    fig.suptitle(title, fontsize=15)

    ax_pos.plot(t_s, tr["setpoint_pct"], color="black", lw=1.6, ls="--", label="setpoint")
    ax_pos.plot(t_s, tr["tps1_pct"], color="tab:blue", lw=1.0, alpha=0.8, label="TPS1")
    ax_pos.plot(t_s, tr["tps2_pct"], color="tab:orange", lw=1.0, alpha=0.8, label="TPS2")
    ax_pos.plot(t_s, tr["pos_pct"], color="tab:green", lw=1.6, label="true position")
    ax_pos.set_ylabel("throttle [% travel]", fontsize=12)
    ax_pos.set_ylim(-3, 103)

    ax_cur.plot(t_s, tr["i_motor_a"], color="tab:red", lw=1.0, label="motor current")
    ax_cur.axhline(0.0, color="0.5", lw=0.6)
    ax_cur.set_ylabel("motor current [A]", fontsize=12)

    ax_duty.plot(t_s, tr["duty"], color="tab:purple", lw=1.0, label="duty")
    ax_duty.axhline(0.0, color="0.5", lw=0.6)
    ax_duty.set_ylabel("duty [-1..1]", fontsize=12)
    ax_duty.set_ylim(-1.1, 1.1)
    ax_duty.set_xlabel("time [s]", fontsize=12)

    limp = state_spans(t_s, tr["ecu_state"], states["LIMP"])
    for ax in (ax_pos, ax_cur, ax_duty):
        for a, b in limp:
            ax.axvspan(a, b, color=LIMP_COLOR, alpha=LIMP_ALPHA, lw=0)
        ax.grid(True, alpha=0.35)
        ax.tick_params(labelsize=11)
        handles, _ = ax.get_legend_handles_labels()
        if limp:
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
    if t_s.size:
        ax_duty.set_xlim(t_s[0], t_s[-1] if t_s[-1] > t_s[0] else t_s[0] + 0.001)

    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=FIG_DPI)
