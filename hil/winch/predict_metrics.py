"""The heave prediction's error (issue 11 item 3): what the ECU predicted against the heave
that came.

The ECU reports, in each ``WINCH_PREDICT`` frame (every 100 ms, once its predictor has found
its wave modes), the heave it predicts for ``mid`` and ``end`` ms after the frame's tick:
``mid = min(200, end)`` (the paper's Fig. 4 shows the error 0.2 s ahead) and ``end = Np * 10 ms
- sp_delay_ms``, the MPC horizon's end (300 ms by default). The plant's trace holds them
(``pred_mid_m``, ``pred_end_m``, ``pred_rx`` = 1 on the ticks a frame arrived, which in
lockstep are the ECU's ticks) and the true heave ``heave_m``. On every frame tick ``k`` at or
after the metric start (``hil.winch.metrics``) whose target ``k + H`` is in the run:

* ``predict_err_mid_rms_cm``, ``predict_err_end_rms_cm``: RMS of ``pred - heave(k + H)``
  [cm of heave, which the winch pays out 1:1]; ``predict_err_end_max_cm`` the largest;
* ``predict_err_mid_mean_abs_rev``: the mean ``|error|`` at ``mid`` in motor revolutions (the
  paper's "average error being 0.12 motor revolutions" at 0.2 s);
* ``predict_hold_end_rms_cm``: the same for the naive prediction, the heave at ``k`` held (what
  the MPC's preview does beyond the delay without the prediction), for comparison;
* ``predict_samples``; ``predict_mid_ms``, ``predict_end_ms``.

None where nothing was evaluated (a PID run, ``predict_enable=0``, a run shorter than the
predictor's first window). Read in chunks: the last ``end`` ticks' predictions wait for their
targets in the next chunk.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware.winch.calibration import MPC_STEP_MS, PARAMS
from plant_emulator.trace import Trace

__all__ = ["predict_horizons_ms", "predict_metrics", "PREDICT_MID_MS"]

PREDICT_MID_MS = 200  # the paper's Fig. 4 (firmware: WinchCal.predict_mid_ms)
_COLUMNS = ("heave_m", "pred_mid_m", "pred_end_m", "pred_rx")


def predict_horizons_ms(values: Mapping[str, Any]) -> tuple[int, int]:
    """``(mid, end)`` from the calibration values (the defaults for those not given), as the
    firmware builds them."""
    v = {**PARAMS.defaults(), **values}
    end = max(0, int(v["mpc_np_steps"]) * MPC_STEP_MS - int(v["sp_delay_ms"]))
    return min(PREDICT_MID_MS, end), end


class _Errors:
    def __init__(self) -> None:
        self.sq = 0.0
        self.abs = 0.0
        self.max = 0.0
        self.n = 0

    def feed(self, e: np.ndarray) -> None:
        if e.size:
            self.sq += float(np.sum(e * e))
            self.abs += float(np.sum(np.abs(e)))
            self.max = max(self.max, float(np.max(np.abs(e))))
            self.n += e.size

    def rms_cm(self) -> float | None:
        return 100.0 * math.sqrt(self.sq / self.n) if self.n else None


def predict_metrics(trace: Trace, values: Mapping[str, Any], start_tick: int,
                    rev_per_m: float) -> dict[str, Any]:
    """The keys of the module docstring; ``start_tick`` the metric window's first tick,
    ``rev_per_m`` the drum's (1 / (pi D))."""
    mid, end = predict_horizons_ms(values)
    errs = {"mid": _Errors(), "end": _Errors(), "hold": _Errors()}
    if all(c in trace for c in _COLUMNS) and len(trace):
        # predictions waiting for their target tick: (target ticks, predicted heave) per kind
        waiting: dict[str, tuple[np.ndarray, np.ndarray]] = {
            k: (np.empty(0, np.int64), np.empty(0)) for k in errs}
        row0 = 0
        for c in trace.chunks(_COLUMNS):
            heave = c["heave_m"].astype(np.float64)
            rows = len(heave)
            ks = row0 + np.flatnonzero(c["pred_rx"] > 0.5)
            ks = ks[ks >= start_tick]
            new = {"mid": (ks + mid, c["pred_mid_m"][ks - row0]),
                   "end": (ks + end, c["pred_end_m"][ks - row0]),
                   "hold": (ks + end, heave[ks - row0])}
            for kind, e in errs.items():
                tgt = np.concatenate((waiting[kind][0], new[kind][0]))
                pred = np.concatenate((waiting[kind][1], new[kind][1].astype(np.float64)))
                here = tgt < row0 + rows
                e.feed(pred[here] - heave[tgt[here] - row0])
                waiting[kind] = (tgt[~here], pred[~here])
            row0 += rows
    m = errs["mid"]
    return {
        "predict_err_mid_rms_cm": m.rms_cm(),
        "predict_err_end_rms_cm": errs["end"].rms_cm(),
        "predict_err_end_max_cm": 100.0 * errs["end"].max if errs["end"].n else None,
        "predict_err_mid_mean_abs_rev": m.abs / m.n * rev_per_m if m.n else None,
        "predict_hold_end_rms_cm": errs["hold"].rms_cm(),
        "predict_samples": errs["end"].n,
        "predict_mid_ms": mid,
        "predict_end_ms": end,
    }
