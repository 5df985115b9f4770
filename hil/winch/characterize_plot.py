"""The plots of ``hil characterize winch``, drawn like the seed paper's figures: speed against
valve voltage (hysteresis, dead band, Fig. 2's gain curve) and efficiency against line speed
(Fig. 8). Imported when a plot is drawn (matplotlib is a slow import)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

EVERY = 20  # draw every 20th tick of a 40 s ramp: 2000 points a curve


def _figure(title: str) -> tuple[Figure, Any]:
    fig = Figure(figsize=(9, 6), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _hysteresis(r: Mapping[str, Any], ax: Any) -> None:
    for name, color in (("dither_off", "C3"), ("dither_on", "C0")):
        tr = r["_curves"][name]
        res = r[name]
        ax.plot(tr["corr_v"][::EVERY], tr["speed_rps"][::EVERY], ".", ms=1.5, color=color,
                label=f"{name.replace('_', ' ')}: width {res['hysteresis_width_v']:.3f} V, "
                      f"top {res['top_speed_rps']:.2f} rps")
    ax.set_xlabel("corrected control voltage u' [V] (dead band removed, before the dither)")
    ax.set_ylabel("motor speed [rps]")
    ax.text(0.02, 0.95, f"width -{r['width_reduction_pct']:.0f} %, top speed "
                        f"+{r['top_speed_gain_pct']:.1f} % with dither (paper: about +10 %)",
            transform=ax.transAxes, va="top")


def _deadband(r: Mapping[str, Any], ax: Any) -> None:
    c = r["_curve"]
    ax.plot(c["v"][::EVERY], c["w"][::EVERY], ".", ms=1.5, color="C0", label="measured")
    for key, paper in (("deadband_lo_v", 4.37), ("deadband_hi_v", 7.12)):
        ax.axvline(r[key], color="C2", label=f"{key} {r[key]:.3f} V (paper {paper} V)")
        ax.axvline(paper, color="0.5", ls=":")
    ax.set_xlabel("valve control voltage [V] (no dead-band correction)")
    ax.set_ylabel("motor speed [rps]")


def _gain(r: Mapping[str, Any], ax: Any) -> None:
    c = r["_curves"]
    g = c["grid"]
    k = r["gain_lin_rps_per_v"]
    ax.plot(g, c["uncorrected"], color="C3", label="actual system (no gain correction)")
    ax.plot(g, k * g, "k--", lw=1, label=f"linear response {k:.2f} rps/V")
    ax.plot(g, c["corrected"], color="C0",
            label=f"with the gain correction (max error {r['linear_max_error_pct']:.1f} % "
                  f"for {r['linear_check_from_v']:g} <= |u| <= {r['linear_check_to_v']:g} V)")
    for x in (-r["gain_knee_v"], r["gain_knee_v"]):
        ax.axvline(x, color="0.6", ls=":")
    ax.plot([-2.0, -2.0], [-3.6, -4.8], "ko", ms=4, label="paper: -2 V linear -3.6 rps, "
                                                          "actual -4.8 rps")
    ax.set_xlabel("corrected control voltage [V] (dead band removed)")
    ax.set_ylabel("motor speed [rps]")


def _efficiency(r: Mapping[str, Any], ax: Any) -> None:
    v = np.array(r["line_speeds_m_s"])
    order = np.argsort(v)
    for f, row in zip(r["loads_n"], r["efficiency_pct"], strict=True):
        ax.plot(v[order], np.array(row)[order], "o-", ms=3, label=f"{f:.0f} N")
    ax.set_xlabel("line speed [m/s] (negative: reeling out)")
    ax.set_ylabel("efficiency [%]")
    ax.set_ylim(0, 100)
    ax.text(0.02, 0.05, f"mean {r['mean_pct']:.0f} % (paper about 60 %); paper: peak 90 % "
                        "reeling out at 8896 N, 80 % at 1112 N; reeling in 26 % / 44 % at low "
                        "speed", transform=ax.transAxes, fontsize=8)


DRAW = {"hysteresis": ("Valve hysteresis, quasi-static triangle", _hysteresis),
        "deadband": ("Valve dead band", _deadband),
        "gain": ("Speed against corrected voltage (paper Fig. 2)", _gain),
        "efficiency": ("Efficiency against line speed (paper Fig. 8)", _efficiency)}


def plot_results(name: str, result: Mapping[str, Any], path: Path) -> None:
    title, draw = DRAW[name]
    fig, ax = _figure(f"winch: {title}")
    draw(result, ax)
    ax.legend(loc="lower right", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
