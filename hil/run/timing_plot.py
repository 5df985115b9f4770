"""``timing.png`` of a realtime run: how the ECU and the plant kept their 1 ms deadlines.

Four histograms from the node reports (their ``histograms``: the non-empty bins of
``hil.run.timing.Histogram``, 1 us wide below 2 ms): per node (rows: ECU, plant) the wake-up
latency (tick start minus its deadline, cyclictest style) and the period jitter
(``|tick start - previous tick start - 1 ms|``). Counts on a log scale (one late tick in a
million must show), times on a log scale (1 us to the worst one), the 1 ms period, which is
also the deadline, marked: a wake-up 1 ms late has lost its period. A matplotlib Agg canvas of
its own, never pyplot: no global backend, safe in any process (as ``hil/etb/plot.py``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from canlayer.timebase import TICK_US

ROLES = (("ecu", "ECU"), ("plant", "plant"))
PANELS = (("wakeup", "wake-up latency (tick start - deadline)"),
          ("period_jitter", "period jitter |period - 1 ms|"))
DISPLAY_BINS_PER_DECADE = 20
MIN_TOP_US = 2 * TICK_US  # the axes reach past the deadline even when every tick was early
FIG_SIZE_IN = (14.0, 8.0)
FIG_DPI = 100
DEADLINE_COLOR = "#cc0000"
BAR_COLOR = "#3366aa"


def display_edges_us(top_us: float) -> np.ndarray:
    """Log-spaced display bin edges from 0.5 us to ``top_us`` (whole us: no display bin is
    narrower than the 1 us bins the histogram has)."""
    decades = np.log10(max(top_us, MIN_TOP_US))
    edges = np.unique(np.ceil(np.logspace(0.0, decades, int(decades * DISPLAY_BINS_PER_DECADE)
                                          + 1)))
    return np.concatenate(([0.5], edges))


def rebin(edges_us: list[float], counts: list[int], display: np.ndarray) -> np.ndarray:
    """Counts of the histogram's bins (by upper edge) summed into the display bins
    ``(display[j], display[j + 1]]``; a bin past the last edge goes into the last one."""
    upper = np.asarray(edges_us, dtype=float)
    j = np.clip(np.searchsorted(display, upper, side="left") - 1, 0, len(display) - 2)
    out = np.zeros(len(display) - 1)
    np.add.at(out, j, np.asarray(counts, dtype=float))
    return out


def _stats_text(loop: Mapping, name: str) -> str:
    prefix = "wakeup" if name == "wakeup" else "period_jitter"
    q = {k: loop.get(f"{prefix}_{k}_us") for k in ("p50", "p99", "p999", "max")}
    text = "  ".join(f"{k.replace('p999', 'p99.9')} {v:.0f}" for k, v in q.items()
                     if v is not None)
    return f"n {loop.get(f'{prefix}_n', 0)}  {text} us"


def _row_title(label: str, report: Mapping) -> str:
    loop = report.get("loop") or {}
    rt = report.get("rt_means") or {}
    cpu = rt.get("cpu")
    means = [rt.get("sched", "SCHED_OTHER"), f"CPU {cpu}" if cpu is not None else "any CPU",
             "mlockall" if rt.get("mlockall") else "no mlockall", f"gc {rt.get('gc', 'on')}"]
    return (f"{label}: {', '.join(means)}; deadline misses {loop.get('deadline_misses', 0)}, "
            f"skipped {loop.get('missed_periods', 0)}, longest run "
            f"{loop.get('max_miss_run', 0)}")


def plot_timing(reports: Mapping[str, Mapping], path: Path, title: str) -> None:
    """Draw the four histograms of ``reports`` (``{"ecu": report, "plant": report}``) into
    ``path``; ValueError when neither report has a histogram (not a realtime run)."""
    hists = {role: (reports.get(role) or {}).get("histograms") or {} for role, _ in ROLES}
    if not any(hists.values()):
        raise ValueError("no timing histograms in the node reports (not a realtime run)")
    top = max([MIN_TOP_US] + [max(h["edges_us"]) for hs in hists.values() for h in hs.values()])
    display = display_edges_us(top * 1.05)
    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(ROLES), len(PANELS), squeeze=False)
    for r, (role, label) in enumerate(ROLES):
        report = reports.get(role) or {}
        for c, (name, what) in enumerate(PANELS):
            ax = axes[r][c]
            h = hists[role].get(name)
            if h:
                values = rebin(h["edges_us"], h["counts"], display)
                ax.stairs(values, display, fill=True, color=BAR_COLOR, baseline=0.5)
                ax.text(0.99, 0.97, _stats_text(report.get("loop") or {}, name),
                        transform=ax.transAxes, ha="right", va="top", fontsize=9,
                        bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
            else:
                ax.text(0.5, 0.5, "not measured", transform=ax.transAxes, ha="center")
            ax.axvline(TICK_US, color=DEADLINE_COLOR, linestyle="--", linewidth=1.2,
                       label="1 ms: the period, and the deadline")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlim(display[0], display[-1])
            ax.set_ylim(bottom=0.5)
            ax.set_xlabel(f"{what} [us]")
            ax.set_ylabel("ticks (log)")
            ax.grid(True, which="major", alpha=0.3)
            ax.legend(loc="upper left", fontsize=8)
            if c == 0:
                ax.set_title(_row_title(label, report), loc="left", fontsize=10)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
