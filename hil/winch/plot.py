"""PNG plot of a winch run, after the paper's Figs. 6 and 7 (matplotlib Agg canvas, no display).

``plot_run`` draws three panels sharing the time axis [s]: (1) the reference (the heave in
motor revolutions delayed by the ECU's ``sp_delay_ms``, what the loop tracks) and the motor's
response [rev], with a right axis in metres of heave (``m = rev * pi * 0.446``, the paper's
16 in drum); (2) the tracking error ``reference - response`` [rev], right axis [cm];
(3) the valve control voltage [V] with the valve's dead band (4.37..7.12 V) marked. The ECU's
INIT (grey) and LIMP (red) periods are shaded on every panel. A private ``FigureCanvasAgg``
rather than pyplot: the global backend is never changed.

``plot_compare`` draws two runs of one reference side by side from their run folders (``hil
plot-compare RUN_PID RUN_MPC``; ``tools/winch_table.py --mpc`` for every reference): panels
(1) and (2) for each, one column per run on the same y-scales, each titled with its
controller and tracking error std (``track_err_std_cm``).

The trace is read in chunks and a long run drawn from per-bin minimum/maximum envelopes stroked
in pieces (``hil.plotting``, shared with the throttle's plot): a run of any length is drawn in
bounded memory.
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
from hil.winch.metrics import SP_DELAY_MS_DEFAULT, delay_ticks, delayed_chunks
from plant_emulator.trace import CHUNK_ROWS, Trace

__all__ = ["TRACE_KEYS", "M_PER_REV", "WinchRun", "decimated", "load_winch_run", "plot_compare",
           "plot_run"]

TRACE_KEYS = ("t_ms", "sp_rev", "pos_rev", "valve_v", "ecu_state")
LINE_KEYS = ("ref_rev", "pos_rev", "err_rev", "valve_v")

M_PER_REV = math.pi * 0.446  # the paper's right axis: 16 in (0.446 m) drum [m/rev]
DEAD_BAND_V = (4.37, 7.12)  # the paper's valve dead band (REFERENCE 3) [V]
SHADES = {"INIT": ("0.6", 0.25), "LIMP": ("#ff9999", 0.35)}  # state: (colour, alpha)
@dataclass(frozen=True)
class Decimated:
    """What is drawn: each line's ``(t_s, y)`` samples, the shaded ``(state, start, end)``
    spans and the first and last tick times (empty without a tick)."""

    bin_rows: int
    lines: dict[str, tuple[np.ndarray, np.ndarray]]
    shaded: list[tuple[str, float, float]]
    t_ends_s: tuple[float, ...]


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
    lines = {k: (joined(ts[k]), joined(ys[k])) for k in LINE_KEYS}
    t_bins = joined(bin_t)
    shaded = [(s, a, b) for s in shade for a, b in spans(t_bins, joined(flags[s]).astype(bool))]
    return Decimated(bin_rows, lines, shaded, t_ends)


def _draw(ax: Axes, d: Decimated, key: str, label: str, **style: Any) -> None:
    draw_line(ax, *d.lines[key], d.bin_rows, label, **style)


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


def _position_panel(ax: Axes, d: Decimated, sp_delay_ms: int) -> None:
    """The reference and the response [rev], heave [m] on the right axis."""
    _draw(ax, d, "ref_rev", f"reference (heave delayed {sp_delay_ms} ms)", color="black",
          lw=1.6)
    _draw(ax, d, "pos_rev", "response (motor angle)", color="tab:red", lw=1.2, ls="--")
    ax.set_ylabel("ang. pos. [rev]", fontsize=12)
    ax.secondary_yaxis("right", functions=(lambda r: r * M_PER_REV,
                                           lambda m: m / M_PER_REV)).set_ylabel(
        "heave [m]", fontsize=12)


def _error_panel(ax: Axes, d: Decimated) -> None:
    """The tracking error [rev], [cm] on the right axis."""
    _draw(ax, d, "err_rev", "error = reference - response", color="tab:blue", lw=1.0)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_ylabel("error [rev]", fontsize=12)
    ax.secondary_yaxis("right", functions=(lambda r: r * M_PER_REV * 100.0,
                                           lambda cm: cm / (M_PER_REV * 100.0))).set_ylabel(
        "error [cm]", fontsize=12)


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

    _position_panel(ax_pos, d, sp_delay_ms)
    _error_panel(ax_err, d)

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


# ------------------------------------------------------------------ PID | MPC side by side


@dataclass(frozen=True)
class WinchRun:
    """What the comparison plot takes from a winch run folder (``hil run winch --out DIR``)."""

    rundir: Path
    trace: Trace
    states: dict[str, int]
    sp_delay_ms: int
    controller: str  # "PID" or "MPC" (the calibration's winch_controller)
    reference: str  # e.g. "testcase", "jonswap Hs 2 m, Tp 9 s, seed 2", a CSV's path
    std_cm: float  # the paper's metric, track_err_std_cm (hil.winch.metrics)
    window_s: tuple[float, float]  # the ticks it is evaluated on [s]


def _reference(cfg: Any) -> str:
    """The heave record a run tracks, from its configuration: runs of one reference give the
    same text."""
    if cfg.profile_csv:
        return str(cfg.profile_csv)
    if cfg.profile != "jonswap":
        return str(cfg.profile)
    from hil.winch.profiles import JONSWAP_HS_M, JONSWAP_TP_S

    hs = cfg.profile_args.get("hs_m", JONSWAP_HS_M)
    tp = cfg.profile_args.get("tp_s", JONSWAP_TP_S)
    return f"jonswap Hs {hs:g} m, Tp {tp:g} s, seed {cfg.seed}"


def load_winch_run(rundir: Path) -> WinchRun:
    """The run in ``rundir`` (its ``run_config.json`` and ``trace.npz``), its tracking error
    std computed from the trace as ``metrics.json``'s is. RunError (one line naming the folder)
    for a missing folder, one that holds no run, a run of another target, or a trace without a
    tracking error to show."""
    from firmware.winch.calibration import CONTROLLERS
    from hil.errors import RunError
    from hil.run.config import RunConfig
    from hil.run.results import ecu_states, load_trace
    from hil.winch.metrics import winch_metrics

    rundir = Path(rundir)
    if not rundir.exists():
        raise RunError(f"{rundir}: no such run folder")
    if not rundir.is_dir():
        raise RunError(f"{rundir}: not a run folder (a file)")
    if not (rundir / "run_config.json").is_file():
        raise RunError(f"{rundir}: not a run folder (no run_config.json; hil run winch --out "
                       f"{rundir} makes one)")
    try:
        cfg = RunConfig.load(rundir)
    except (OSError, ValueError, TypeError) as exc:
        raise RunError(f"{rundir}/run_config.json: not a run configuration ({exc})") from None
    if cfg.target != "winch":
        raise RunError(f"{rundir}: a {cfg.target} run, not a winch run")
    try:
        target = cfg.get_target()
        values = target.ecu.params.resolve(cfg.calibration_overrides(target))
        plant = cfg.plant_values(target)
    except ValueError as exc:  # TargetError, CalibrationError
        raise RunError(f"{rundir}/run_config.json: {exc}") from None
    trace = load_trace(rundir)
    missing = [k for k in (*TRACE_KEYS, "speed_rps", "line_speed_m_s", "power_in_w", "corr_v")
               if k not in trace]
    if missing:
        raise RunError(f"{rundir}/trace.npz: not a winch trace (no {', '.join(missing)})")
    states = ecu_states(target, target.bus_spec())
    m = winch_metrics(trace, values, states, plant)
    if m["track_err_std_cm"] is None:
        raise RunError(f"{rundir}: no tick in RUN after the transient, no tracking error to "
                       "show")
    return WinchRun(rundir, trace, states, int(values["sp_delay_ms"]),
                    CONTROLLERS[int(values["winch_controller"])].upper(), _reference(cfg),
                    float(m["track_err_std_cm"]), tuple(m["metric_window_s"]))


def plot_compare(run_a: Path, run_b: Path, out_png: Path) -> Figure:
    """Two winch runs of one reference side by side (the paper's Figs. 6 and 7 for the PID and
    the MPC), a 1600x1000 px PNG at ``out_png`` (parent directories created): one column per
    run, ``run_a`` left; top, the reference and the response [rev] with heave [m] on the right;
    bottom, the error [rev] with [cm] on the right; both columns on the same y-scales, each
    titled with its controller and tracking error std. Returns the figure (its ``axes``: the
    four panels, row by row).

    RunError (one line) for a folder :func:`load_winch_run` refuses, or two runs of different
    references."""
    from hil.errors import RunError

    runs = [load_winch_run(run_a), load_winch_run(run_b)]
    if runs[0].reference != runs[1].reference:
        raise RunError(f"{runs[0].rundir} and {runs[1].rundir} track different references "
                       f"({runs[0].reference}; {runs[1].reference}): compare runs of one")
    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex="all", sharey="row",
                        gridspec_kw={"height_ratios": [3, 1.6]})
    fig.suptitle(f"WINCH {runs[0].reference}: {runs[0].controller} | {runs[1].controller}",
                 fontsize=15)
    t_ends: list[float] = []
    for col, r in enumerate(runs):
        d = decimated(r.trace, r.states, delay_ticks({"sp_delay_ms": r.sp_delay_ms}))
        ax_pos, ax_err = axes[0][col], axes[1][col]
        _position_panel(ax_pos, d, r.sp_delay_ms)
        _error_panel(ax_err, d)
        ax_pos.set_title(f"{r.controller}: tracking error std {r.std_cm:.2f} cm "
                         f"({r.window_s[0]:.3g}-{r.window_s[1]:.3g} s)", loc="left", fontsize=13,
                         pad=24)  # above the legend row
        ax_err.set_xlabel("time [s]", fontsize=12)
        if col:  # the shared scale's numbers are on the left column's axis
            ax_pos.set_ylabel("")
            ax_err.set_ylabel("")
        for ax in (ax_pos, ax_err):
            _finish(ax, d)
        t_ends += d.t_ends_s
    if t_ends:
        t0, t1 = min(t_ends), max(t_ends)
        axes[1][0].set_xlim(t0, t1 if t1 > t0 else t0 + 0.001)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=FIG_DPI)
    return fig
