"""The throttle's metrics: tracking (``hil.metrics``) on the plant trace, and the step bound."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from hil.metrics import compute_metrics
from plant_emulator.etb.time_optimal import time_optimal_step


def etb_metrics(trace: dict[str, np.ndarray], values: Mapping[str, Any],
                states: Mapping[str, int]) -> dict:
    """Tracking metrics while the ECU is in RUN, plus the plant's time-optimal bound of the
    largest step at the calibration's duty limit (``rise_time_bound_ms``)."""
    run_mask = trace["ecu_state"] == states["RUN"]
    m = compute_metrics(trace["t_ms"], trace["setpoint_pct"], trace["pos_pct"], run_mask)
    bound = None
    if m.get("step_from_pct") is not None and m.get("step_to_pct") is not None:
        b = time_optimal_step(from_pct=m["step_from_pct"], to_pct=m["step_to_pct"],
                              duty_limit=float(values["duty_max"]))
        bound = b["rise_time_ms"]
    rise = m.get("rise_time_ms")
    return {**m, "rise_time_bound_ms": bound,
            "rise_time_ratio": rise / bound if bound and rise else None}
