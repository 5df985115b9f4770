"""Metrics of the ECU's online friction estimation (``firmware/etb/adapt.py``), from the trace.

The ECU's estimates are the ``ETB_ADAPT`` frame's values as the plant received them
(``fc_est_a``, ``ic_est_a``, ``trace_p``); the plant's true values in the same current units
are its own columns (``fc_true_a``, ``preload_true_a``: Coulomb friction and spring preload
over Km, with any wear fault applied), so a drifting plant is compared tick by tick.

* ``adapt_{fc,ic}_est_a``, ``adapt_{fc,ic}_true_a``: the last tick's estimate and true value [A];
  ``adapt_{fc,ic}_error_pct``: their difference in % of the true value;
* ``adapt_{fc,ic}_converged_s``: the first time after which the estimate stays within
  ``CONVERGED_BAND`` (10 %) of the true value to the end of the run [s from the start]; None if
  it is outside on the last tick;
* ``adapt_trace_p``: trace(P) on the last tick.

Read in chunks: bounded memory for a run of any length.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from plant_emulator.trace import Trace

CONVERGED_BAND = 0.10
PAIRS = (("fc", "fc_est_a", "fc_true_a"), ("ic", "ic_est_a", "preload_true_a"))
COLUMNS = ("t_ms", "trace_p", *(c for _, est, true in PAIRS for c in (est, true)))


def adapt_metrics(trace: Trace, values: Mapping[str, Any]) -> dict:
    if not int(values.get("adapt_enable", 0)) or len(trace) == 0:
        return {}
    converged_ms = {name: None for name, _, _ in PAIRS}  # the tick after the last bad one
    pending = {name: True for name, _, _ in PAIRS}  # no good tick after the last bad one yet
    last: dict[str, float] = {}
    for c in trace.chunks(COLUMNS):
        t = c["t_ms"].astype(np.float64)
        for name, est, true in PAIRS:
            bad = np.flatnonzero(np.abs(c[est] - c[true]) > CONVERGED_BAND * np.abs(c[true]))
            if bad.size:
                i = int(bad[-1]) + 1
                pending[name] = i >= t.size
                converged_ms[name] = None if pending[name] else float(t[i])
            elif pending[name]:
                converged_ms[name], pending[name] = float(t[0]), False
            last[est], last[true] = float(c[est][-1]), float(c[true][-1])
        last["trace_p"] = float(c["trace_p"][-1])
    out: dict[str, Any] = {}
    for name, est, true in PAIRS:
        ms = converged_ms[name]
        out[f"adapt_{name}_est_a"] = last[est]
        out[f"adapt_{name}_true_a"] = last[true]
        out[f"adapt_{name}_error_pct"] = (100.0 * (last[est] - last[true]) / last[true]
                                          if last[true] else None)
        out[f"adapt_{name}_converged_s"] = None if ms is None else ms / 1000.0
    out["adapt_trace_p"] = last["trace_p"]
    return out
