"""A second target defined only in the tests: the platform runs it without a change outside
these files (``HIL_TARGETS=dummy_target`` with ``tests/`` on the path).

* firmware (``app.py``): a P controller in Q8, INIT -> RUN after 5 valid ticks, LIMP on a
  sensor timeout; its calibration is a two-parameter ``ParamSet``;
* plant (``plant.py``): an integrator ``x' = u`` with a seeded offset;
* bus: ``dummy.dbc``, two frames (sensor and command, the command being the tick-end frame);
* bench side: one profile (``step``), an RMS-error metric and a one-panel plot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from canlayer.timebase import TICK_S
from dummy_target.app import DTC_INFO, PARAMS, SIGNAL_MAP, DummyApp, build_calibration
from dummy_target.plant import DummyBench
from firmware.node import EcuDefinition
from hil.targets import Target
from plant_emulator.node import PlantDefinition
from plant_emulator.trace import Trace

HERE = Path(__file__).resolve().parent


def make_profile(name: str, duration_s: float, seed: int) -> np.ndarray:
    n = round(duration_s / TICK_S)
    sp = np.zeros(n)
    sp[n // 4:] = 20.0
    return sp


def load_profile_csv(path: str, duration_s: float) -> np.ndarray:
    raise ValueError("the dummy target has no CSV profiles")


def metrics(trace: Trace, values: dict, states: dict, plant: dict | None) -> dict:
    """Read in chunks, as the runner wants it (no whole column of a long run is held)."""
    squares_mm2, n, final_mm = 0.0, 0, None
    for c in trace.chunks(("setpoint_mm", "pos_mm", "ecu_state")):
        run = c["ecu_state"] == states["RUN"]
        squares_mm2 += float(np.sum((c["setpoint_mm"][run] - c["pos_mm"][run]) ** 2))
        n += int(run.sum())
        final_mm = float(c["pos_mm"][-1])
    return {"rms_error_mm": float(np.sqrt(squares_mm2 / n)) if n else None,
            "final_pos_mm": final_mm}


def plot(trace: Trace, path: Path, title: str, states: dict, values: dict) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    every = max(1, len(trace) // 2000)  # a test-only plot: every n-th tick is enough
    parts = [{k: v[::every] for k, v in c.items()}
             for c in trace.chunks(("t_ms", "setpoint_mm", "pos_mm"), rows=every * 1000)]
    t, sp, pos = (np.concatenate([p[k] for p in parts]) if parts else np.zeros(0)
                  for k in ("t_ms", "setpoint_mm", "pos_mm"))
    fig = Figure(figsize=(6, 3))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot(t, sp, "--", t, pos)
    ax.set_title(title)
    fig.savefig(path)


ECU = EcuDefinition(target="dummy", node="DUMMY_ECU", dbc_files=(str(HERE / "dummy.dbc"),),
                    app_class=DummyApp, params=PARAMS, build_calibration=build_calibration,
                    signal_map=SIGNAL_MAP, dtc_info=DTC_INFO,
                    status_state=("DUMMY_COMMAND", "EcuState"))
PLANT = PlantDefinition(target="dummy", nodes=("DUMMY_PLANT",),
                        dbc_files=(str(HERE / "dummy.dbc"),), make_bench=DummyBench,
                        fault_kinds={}, fault_message="DUMMY_SENSOR",
                        status_state=("DUMMY_COMMAND", "EcuState"))
TARGET = Target(name="dummy", description="test-only P controller on an integrator", ecu=ECU,
                plant=PLANT, profiles=("step",), default_profile="step", csv_header="-",
                make_profile=make_profile, load_profile_csv=load_profile_csv, metrics=metrics,
                plot=plot, key_metrics=("rms_error_mm", "final_pos_mm"))
