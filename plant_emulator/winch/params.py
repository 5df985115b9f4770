"""Physical parameters of the proportional-valve winch plant.

Everything is SI-like and lumped to the motor shaft, with the units a hydraulics datasheet uses
(bar, L/min, L/rev, rps) named in each field. Sources, written in each parameter's doc:

* [PAPER]  the seed paper (seeds/proportional-valve-winch-heave-mpc.txt), sections II and V:
  Danfoss PVG class 4-way 3-position proportional valve, 0..10 V control, dead band 4.37..7.12 V,
  first-order speed response with a corner near 24 rad/s after the dead band is removed, gain
  1.8 rps/V (a -2 V linear demand meant -3.6 rps) that turns steeper beyond 1.68 V (-2 V gave
  -4.8 rps), a 0.446 m drum, an unloaded testbed, and the simulator's efficiency (Fig. 8).
* [REF3]   REFERENCE.md section 3 (digits the paper's text lost, the play operator, PVE
  conventions: neutral 0.5 Us, supply Us = 10 V).
* [ASSUMED] written next to the field, with the reason. "Tuned" means the value was chosen so that
  the paper's observations come out on this model (the figures are in the model's docstring and
  checked by tests/winch/test_winch_plant.py); the paper gives no such number.

Each parameter is declared once, below, with ``canlayer.params`` (unit, default, range, group,
doc with its source): ``hil plant-params winch`` lists them and ``hil run winch --plant FILE``
runs another winch. :class:`WinchParams` is the typed record built from the resolved values
(``winch_params``); ``DEFAULT_WINCH`` is the default one.

Change during a run is a fault, not a parameter (``plant_emulator/winch/bench.py``):
``load-step:NEWTONS@T``, ``spool-stuck:MS@T``, ``encoder-jump:COUNTS@T``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

from canlayer.params import ParamSet, Rule, Value, at_most, integer, less_than, real
from canlayer.timebase import TICK_S

# the paper's numbers that several declarations use
DEADBAND_LO_V = 4.37  # [PAPER] below: reel out
DEADBAND_HI_V = 7.12  # [PAPER] above: reel in
GAIN_RPS_PER_V = 1.8  # [PAPER] -2 V linear demand = -3.6 rps
KNEE_V = 1.68  # [PAPER] the gain turns nonlinear beyond +-1.68 V (corrected)
NONLINEAR_POINT_V, NONLINEAR_POINT_RPS = 2.0, 4.8  # [PAPER] -2 V gave -4.8 rps
#: Slope beyond the knee that puts the paper's point on a straight segment:
#: (4.8 - 1.8 * 1.68) / (2 - 1.68) = 5.55 rps/V.
GAIN_BEYOND_KNEE_RPS_PER_V = round((NONLINEAR_POINT_RPS - GAIN_RPS_PER_V * KNEE_V)
                                   / (NONLINEAR_POINT_V - KNEE_V), 12)
LBF_N = 4.4482216152605  # one pound-force, N
#: The paper's simulated load cases, 250, 500, 1000 and 2000 lbf [PAPER Fig. 8].
PAPER_LOADS_N = tuple(round(lbf * LBF_N) for lbf in (250, 500, 1000, 2000))

_VALVE, _FLOW, _MOTOR, _LOAD, _PUMP, _INTEGRATION = (
    "valve", "flow map", "motor and drum", "line load", "pump", "integration")

PLANT_PARAMS = ParamSet([
    # --- valve: solenoid (pilot) -> play (hysteresis) -> spool
    real("supply_v", "V", 10.0, 5.0, 30.0, _VALVE,
         "Us: valve supply; the control voltage is clamped to 0..Us [PAPER: 0..10 V control; "
         "REF3: PVE neutral 0.5 Us]."),
    real("deadband_lo_v", "V", DEADBAND_LO_V, 0.0, 30.0, _VALVE,
         "Lower dead-band edge of the spool: below it the valve reels out [PAPER: 4.37 V]."),
    real("deadband_hi_v", "V", DEADBAND_HI_V, 0.0, 30.0, _VALVE,
         "Upper dead-band edge of the spool: above it the valve reels in [PAPER: 7.12 V]. "
         "Inside [lo, hi] the spool blocks all flow. The neutral command (before the first "
         "frame and after a timeout) is the centre (lo + hi)/2 = 5.745 V."),
    real("solenoid_tau_s", "s", 0.0035, 1e-4, 0.05, _VALVE,
         "First-order lag of the pilot solenoid (PVE pilot stage) from the control voltage "
         "to its force, V-equivalent [ASSUMED, tuned: a few ms; it sets how much of a 100 Hz "
         "dither reaches the play: 0.3 V peak held per 1 ms tick arrives as about 0.12 V]."),
    real("play_half_width_v", "V", 0.165, 0.0, 2.0, _VALVE,
         "r: half width of the play (backlash) operator y = min(max(y, x - r), x + r) that "
         "models the spool's hysteresis (flow forces, residual magnetism, spool inertia: "
         "[PAPER]); without dither the up and down branches are 2 r apart [ASSUMED, tuned: with "
         "the dither reaching the play the width becomes 2 max(r - a, 0) (REF3), about a third "
         "of 2 r, and the top speed of a +-2.5 V corrected ramp rises by about 10 % (PAPER: "
         "'a 10 % increase in the maximum angular velocity', REF3)]."),
    real("spool_tau_s", "s", 0.010, 1e-4, 0.05, _VALVE,
         "First-order lag of the main spool after the play, V-equivalent [ASSUMED: 10 ms, "
         "the spool's travel time; it averages the dither's remains out of the flow]."),
    # --- flow map: spool beyond the dead band -> no-load motor speed
    real("gain_rps_per_v", "rps/V", GAIN_RPS_PER_V, 0.01, 20.0, _FLOW,
         "No-load motor speed per volt of spool beyond the dead-band edge, up to the knee "
         "[PAPER: 1.8 rps/V, a -2 V linear demand meant -3.6 rps]."),
    real("knee_v", "V", KNEE_V, 0.01, 5.0, _FLOW,
         "Corrected voltage where the gain turns steeper [PAPER: +-1.68 V]."),
    real("gain_beyond_knee_rps_per_v", "rps/V", GAIN_BEYOND_KNEE_RPS_PER_V, 0.01, 50.0, _FLOW,
         "Slope beyond the knee: (4.8 - 1.8 * 1.68)/(2 - 1.68) = 5.55 rps/V, so that -2 V "
         "gives -4.8 rps [PAPER]. The paper's curve beyond the point is not given; the "
         "segment is continued up to the pump's flow limit [ASSUMED]."),
    real("pump_max_flow_lpm", "L/min", 380.0, 10.0, 2000.0, _FLOW,
         "Pump flow limit: the valve's flow (motor plus leakage) is capped at this minus the "
         "pilot flow, i.e. about 7.9 rps with the default motor [ASSUMED: sized above the "
         "top speed of the +-2.5 V corrected range, because the paper saw dither raise the "
         "top speed, which a pump-limited top speed would not show; an Eaton PVM141 class "
         "pump (141 cm^3/rev) near 2700 rpm]."),
    real("speed_tau_s", "s", 1.0 / 24.0, 0.005, 1.0, _FLOW,
         "Time constant of the whole chain from the corrected voltage to the motor speed "
         "[PAPER: first order with a corner near 24 rad/s, 1/24 s]. The motor stage's own lag "
         "is this minus solenoid_tau_s and spool_tau_s (the same sum of time constants, so the "
         "chain's step response still reaches 63 % at about 1/24 s)."),
    # --- motor and drum
    real("motor_displacement_l", "L/rev", 0.8, 0.01, 20.0, _MOTOR,
         "D: radial piston motor displacement [ASSUMED: Black Bruin BB4 class, the paper's "
         "BB4-8 motor; 0.8 L/rev puts the heaviest load (8896 N on the 0.223 m drum radius, "
         "1984 N m) at 156 bar]."),
    real("motor_leak_lpm_per_bar", "L/min/bar", 0.128, 0.0, 5.0, _MOTOR,
         "C: laminar leakage of motor and valve, Q_leak = C dp, from the high to the low side "
         "[ASSUMED, tuned: the paper's simulator added orifices for the manufacturer's "
         "leakage; this value makes its low-speed reel-in efficiencies (26 % at 8896 N, "
         "44 % at 1112 N, at 0.25 m/s) come out. 20 L/min at 156 bar: a heavy load creeps "
         "out at about 0.57 m/s with the valve at neutral]."),
    real("motor_friction_nm", "N m", 38.0, 0.0, 2000.0, _MOTOR,
         "Coulomb friction torque of motor and drum bearings, against the motion "
         "[ASSUMED, tuned: 38 N m = 3 bar of motor pressure, 2 % of the heaviest load's "
         "torque]."),
    real("drum_diameter_m", "m", 0.446, 0.05, 5.0, _MOTOR,
         "Winch drum diameter: line per motor revolution pi * 0.446 = 1.401 m [PAPER: "
         "16 in, 0.446 m]."),
    integer("encoder_cpr", "counts/rev", 4096, 1, 1 << 20, _MOTOR,
            "Encoder counts per motor revolution [ASSUMED: a 12-bit incremental encoder, "
            "0.34 mm of line per count]."),
    # --- line load
    real("static_load_n", "N", 0.0, 0.0, 60000.0, _LOAD,
         "Static line tension (the load hanging on the line) [PAPER: the testbed was "
         "unloaded; the simulator's loads were 1112..8896 N]. Fault load-step:NEWTONS@T adds "
         "to it; the tension never goes below 0 (a line cannot push)."),
    real("load_noise_n", "N", 2.0, 0.0, 1000.0, _LOAD,
         "Sigma of the Gaussian noise of the load pin's measurement (seeded; the physics "
         "uses the true tension) [ASSUMED: 2 N, about 0.03 % of a 10 kN pin]."),
    # --- load-sensing pump and valve pressures
    real("ls_margin_bar", "bar", 3.5, 0.0, 50.0, _PUMP,
         "Load-sensing margin: the pump holds its outlet this far above the motor's inlet "
         "pressure [ASSUMED, tuned: the paper's simulator held the valve's pressure drop as "
         "a measured function of the control signal; 3.5 bar makes the lightest load's "
         "reel-in efficiency climb to about 68 % at 3 m/s, as the paper's did]."),
    real("standby_bar", "bar", 4.5, 0.0, 100.0, _PUMP,
         "Pump standby pressure: its outlet never falls below it (neutral valve, and while "
         "the load overruns the motor when reeling out) [ASSUMED, tuned: sets the reel-out "
         "efficiency; 4.5 bar gives the lightest load's peak of about 80 % (PAPER). Real "
         "load-sensing pumps stand by nearer 15..25 bar; the paper's simulator used an "
         "identified pump model whose numbers it does not give]."),
    real("return_back_bar", "bar", 1.0, 0.0, 50.0, _PUMP,
         "Back pressure of the return line at the motor's outlet (and of the inlet while "
         "the load overruns) [ASSUMED: 1 bar, a short return line with a filter]."),
    real("pilot_flow_lpm", "L/min", 2.6, 0.0, 50.0, _PUMP,
         "Flow the pump delivers besides the motor's: pilot supply of the electro-hydraulic "
         "actuator and the load-sense bleed [ASSUMED, tuned with the leakage: the low-speed "
         "efficiencies]."),
    real("pump_vol_eff", "-", 0.95, 0.1, 1.0, _PUMP,
         "Pump volumetric efficiency [ASSUMED: a swash-plate piston pump]. Only the pump's "
         "shaft power uses it; the paper's efficiency takes the flow and pressure leaving "
         "the pump."),
    real("pump_mech_eff", "-", 0.92, 0.1, 1.0, _PUMP,
         "Pump hydro-mechanical efficiency [ASSUMED]; shaft power only (see pump_vol_eff)."),
    real("relief_bar", "bar", 250.0, 10.0, 700.0, _PUMP,
         "Pump pressure limit (relief / pressure compensator): reeling in against more than "
         "relief - back - margin of motor pressure the valve's flow falls away (the meter-in "
         "loses its pressure drop) [ASSUMED: 250 bar, above the heaviest paper load's 156 "
         "bar]."),
    # --- integration
    integer("substeps", "-", 10, 1, 100, _INTEGRATION,
            "Fixed substeps per 1 ms bench tick: 10 = 10 kHz, h = 0.1 ms [ASSUMED: the play "
            "operator is the nonlinear part and needs sub-tick resolution for a dither up to "
            "250 Hz (REF3: a 1 kHz loop can synthesize up to 250 Hz) behind a few-ms solenoid "
            "lag]."),
], [
    less_than("deadband_lo_v", "deadband_hi_v", "the dead band is a band"),
    at_most("deadband_hi_v", "supply_v", "the control voltage never exceeds the supply"),
    Rule(("solenoid_tau_s", "spool_tau_s", "speed_tau_s"),
         lambda a, b, t: t - a - b >= 0.002,
         "{speed_tau_s} must exceed {solenoid_tau_s} + {spool_tau_s} by at least 2 ms (the "
         "motor stage's own lag is what is left)"),
    at_most("standby_bar", "relief_bar", "the pump's standby is below its limit"),
    Rule(("return_back_bar", "ls_margin_bar", "relief_bar"), lambda b, m, r: b + m < r,
         "{relief_bar} must exceed {return_back_bar} + {ls_margin_bar} (else no flow at all)"),
])
"""The winch plant's declared parameters (``hil plant-params winch``)."""


@dataclass(frozen=True)
class WinchParams:
    """Typed parameter record of the winch plant, built from the resolved values of
    :data:`PLANT_PARAMS` (``winch_params``), which declares each field's unit, range and source;
    ``DEFAULT_WINCH`` is the default record."""

    # --- valve
    supply_v: float  # V
    deadband_lo_v: float  # V
    deadband_hi_v: float  # V
    solenoid_tau_s: float  # s
    play_half_width_v: float  # r, V
    spool_tau_s: float  # s
    # --- flow map
    gain_rps_per_v: float  # rps/V
    knee_v: float  # V
    gain_beyond_knee_rps_per_v: float  # rps/V
    pump_max_flow_lpm: float  # L/min
    speed_tau_s: float  # s (the whole chain)
    # --- motor and drum
    motor_displacement_l: float  # L/rev
    motor_leak_lpm_per_bar: float  # L/min/bar
    motor_friction_nm: float  # N m
    drum_diameter_m: float  # m
    encoder_cpr: int  # counts/rev
    # --- line load
    static_load_n: float  # N
    load_noise_n: float  # N, sigma
    # --- pump
    ls_margin_bar: float  # bar
    standby_bar: float  # bar
    return_back_bar: float  # bar
    pilot_flow_lpm: float  # L/min
    pump_vol_eff: float  # -
    pump_mech_eff: float  # -
    relief_bar: float  # bar
    # --- integration
    substeps: int  # per bench tick

    @property
    def neutral_v(self) -> float:
        """Dead-band centre, V: the valve command before the first frame and after a timeout
        (a PVE driver's fault reaction)."""
        return 0.5 * (self.deadband_lo_v + self.deadband_hi_v)

    @property
    def motor_tau_s(self) -> float:
        """The motor stage's own lag, s: ``speed_tau_s - solenoid_tau_s - spool_tau_s``."""
        return self.speed_tau_s - self.solenoid_tau_s - self.spool_tau_s

    @property
    def line_per_rev_m(self) -> float:
        """Line per motor revolution, m: pi * drum diameter (1.401 m)."""
        return math.pi * self.drum_diameter_m

    @property
    def bar_per_n(self) -> float:
        """Motor pressure per newton of line tension, bar/N: 2 pi (D_drum/2) / D_m."""
        return (2.0 * math.pi * 0.5 * self.drum_diameter_m
                / (self.motor_displacement_l * 1e-3) / 1e5)

    @property
    def friction_bar(self) -> float:
        """Motor pressure that the friction torque takes, bar: 2 pi T_f / D_m."""
        return 2.0 * math.pi * self.motor_friction_nm / (self.motor_displacement_l * 1e-3) / 1e5

    @property
    def substep_s(self) -> float:
        """Substep length h = tick / substeps, s."""
        return TICK_S / self.substeps


def winch_params(values: Mapping[str, Value] | None = None) -> WinchParams:
    """The plant record from resolved values of :data:`PLANT_PARAMS` (all of them; None: the
    defaults). Resolve user input first: ``winch_params(PLANT_PARAMS.resolve(overrides))``."""
    vals = PLANT_PARAMS.defaults() if values is None else values
    return WinchParams(**{f.name: vals[f.name] for f in fields(WinchParams)})


DEFAULT_WINCH = winch_params()
