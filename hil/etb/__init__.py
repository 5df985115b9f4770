"""The ``etb`` target: electronic throttle body ECU and plant (seed:
throttle-by-wire-adaptive-friction). The bench side: setpoint profiles (``profiles.py``),
metrics (``metrics.py``), plot (``plot.py``)."""

from __future__ import annotations

from firmware.etb import ECU
from firmware.etb.calibration import PARAMS
from hil.etb.metrics import etb_metrics
from hil.etb.profiles import CSV_HEADER, PROFILES, csv_setpoints, profile_setpoints
from hil.targets import Experiments, Target, TargetOption
from plant_emulator.etb import PLANT


def plot_run(trace, path, title, states, values) -> None:  # type: ignore[no-untyped-def]
    """``hil.etb.plot.plot_run``, imported when a plot is drawn: the node processes never draw,
    and matplotlib is the largest import of a child's start-up (seconds in a software VM)."""
    from hil.etb.plot import plot_run as draw

    draw(trace, path, title, states)


TARGET = Target(
    name="etb",
    description="electronic throttle body (position PID, friction compensation, dual TPS)",
    ecu=ECU,
    plant=PLANT,
    profiles=PROFILES,
    default_profile="step",
    csv_header=CSV_HEADER,
    make_profile=profile_setpoints,
    load_profile_csv=csv_setpoints,
    metrics=etb_metrics,
    plot=plot_run,
    key_metrics=("rms_error_pct", "max_abs_error_pct", "rise_time_ms", "rise_time_bound_ms",
                 "overshoot_pct", "settling_time_ms", "steady_state_error_pct", "max_stick_ms"),
    options=(TargetOption("compensation", "friction_mode", PARAMS["friction_mode"].choices,
                          "stribeck", "friction compensator (= --set friction_mode=...)"),),
    identify=Experiments(
        choices=("spring", "stribeck", "frf", "all"), module="hil.etb.identify",
        help="spring (quasi-static ramp), stribeck (friction against speed), frf (closed-loop "
             "multisine, G_th), all (the three, one calibration)",
        figures=("identify.png",)),
    commands=("hil.etb.cli",),
    bench="hil.etb.bench",
    startup_modules=("hil.etb.identify",),
)
