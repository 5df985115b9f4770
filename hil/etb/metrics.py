"""The throttle's metrics: tracking (``hil.etb.tracking``) on the plant trace, and the step
bound."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

from hil.etb.adapt_metrics import adapt_metrics
from hil.etb.tracking import TickChunk, tracking_metrics
from plant_emulator.etb.params import etb_params
from plant_emulator.etb.time_optimal import time_optimal_step
from plant_emulator.trace import Trace

COLUMNS = ("t_ms", "setpoint_pct", "pos_pct", "ecu_state")


def etb_metrics(trace: Trace, values: Mapping[str, Any], states: Mapping[str, int],
                plant: Mapping[str, Any] | None = None) -> dict:
    """Tracking metrics while the ECU is in RUN, plus the time-optimal bound of the largest step
    at the calibration's duty limit on the run's plant (``rise_time_bound_ms``; ``plant``: the
    resolved plant parameters, None for the defaults), and the online
    friction estimation's (``hil.etb.adapt_metrics``). The trace is read in chunks: a run of
    any length holds one."""

    def chunks() -> Iterator[TickChunk]:
        for c in trace.chunks(COLUMNS):
            yield c["t_ms"], c["setpoint_pct"], c["pos_pct"], c["ecu_state"] == states["RUN"]

    m = tracking_metrics(chunks)
    bound = None
    if m.get("step_from_pct") is not None and m.get("step_to_pct") is not None:
        b = time_optimal_step(etb_params(plant), from_pct=m["step_from_pct"],
                              to_pct=m["step_to_pct"],
                              duty_limit=float(values["duty_max"]))
        bound = b["rise_time_ms"]
    rise = m.get("rise_time_ms")
    return {**m, "rise_time_bound_ms": bound,
            "rise_time_ratio": rise / bound if bound and rise else None,
            **adapt_metrics(trace, values)}
