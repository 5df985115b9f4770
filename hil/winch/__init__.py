"""The ``winch`` target: proportional-valve winch ECU and plant for active heave compensation
(seed: proportional-valve-winch-heave-mpc). The bench side: heave references
(``profiles.py``), metrics (``metrics.py``), the MPC's solves against a float reference
(``mpc_check.py``), plot (``plot.py``), the paper's characterization experiments
(``characterize.py``)."""

from __future__ import annotations

from firmware.winch import ECU
from hil.targets import Experiments, ProfileOption, Target
from hil.winch.metrics import winch_metrics
from hil.winch.mpc_check import PROBE as MPC_PROBE
from hil.winch.profiles import CSV_HEADER, PROFILES, csv_setpoints, profile_setpoints
from plant_emulator.winch import PLANT


def plot_run(trace, path, title, states, values) -> None:  # type: ignore[no-untyped-def]
    """``hil.winch.plot.plot_run`` with the run's set-point delay, imported when a plot is
    drawn (the node processes never draw; matplotlib is a slow import)."""
    from hil.winch.plot import plot_run as draw

    draw(trace, path, title, states, sp_delay_ms=int(values["sp_delay_ms"]))


TARGET = Target(
    name="winch",
    description="proportional-valve winch for heave compensation (dither, dead band and gain "
                "correction, PID)",
    ecu=ECU,
    plant=PLANT,
    profiles=PROFILES,
    default_profile="testcase",
    csv_header=CSV_HEADER,
    make_profile=profile_setpoints,
    load_profile_csv=csv_setpoints,
    metrics=winch_metrics,
    plot=plot_run,
    key_metrics=("track_err_std_cm", "track_err_max_cm", "track_err_std_rev", "max_speed_rps",
                 "hysteresis_width_v", "mean_power_in_w"),
    profile_options=(
        ProfileOption("hs", "hs_m", "jonswap: significant wave height Hs, m (default 2)"),
        ProfileOption("tp", "tp_s", "jonswap: peak period Tp, s (default 9)"),
    ),
    probe=MPC_PROBE,  # the MPC's solves against a float reference (hil.winch.mpc_check)
    identify=Experiments(
        choices=("winch",), module="hil.winch.identify",
        help="winch (the MPC's prediction model: gain and time constant from corrected "
             "voltage to speed)"),
    commands=("hil.winch.cli",),
    bench="hil.winch.bench",
    startup_modules=("hil.winch.identify", "hil.winch.characterize"),
)
