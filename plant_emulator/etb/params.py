"""Physical parameters of the electronic throttle body (ETB) plant.

Everything is SI and lumped to the throttle-plate shaft (the gearbox ratio is folded into B,
Km and the friction/spring torques; the inertia is built from its parts, see ``inertia``).
Sources:

* [DV-E5]  REFERENCE.md section 2, "typical parameters from another public ETB identification
  (Bosch DV-E5 class, lumped to the plate)": B, Km = Kb, Ra, La, spring, preload, Coulomb.
  A third-party transcription: plausible orders of magnitude, not a datasheet.
* [LOH13]  Loh et al. 2013, DV-E5 identification, as commonly reproduced: motor rotor inertia
  3.2e-6 kg m^2, gear ratio 20, plate (+ plate-side gear) inertia 2.1e-3 kg m^2. The earlier
  single value J = 0.0021 kg m^2 was that plate figure alone, labelled "motor + gear + plate":
  it left out the rotor, which the gear reflects to the plate with the ratio squared.
* [SEED]   Panzani, Corno, Savaresi, "Design of an adaptive throttle-by-wire control system for a
  sport motorbike" (seeds/throttle-by-wire-adaptive-friction.txt). Its identified Stribeck
  parameters were printed "[.45,35,.7]" with digits lost; we read them as Fs = 0.45, Fc = 0.35
  (current units, so only the ratio Fs/Fc = 1.29 ~ 1.3 is used) and vs = 0.7 (see below).
* [ASSUMED] written next to the field, with the reason.

Each parameter is declared once, below, with ``canlayer.params`` (unit, default, physical range,
group, and a doc that carries its source): ``hil plant-params etb`` lists them, ``hil
plant-params etb --toml`` writes the full default plant file and ``hil run etb --plant FILE``
runs another throttle body. :class:`EtbParams` is the typed record built from the resolved values
(``etb_params``); ``DEFAULT_ETB`` is the default one. Two fields are not parameters: the ADC's
full scale ``adc_max`` and the current's Q format ``current_q_bits`` are the bus's format, fixed
by ``dbc/etb.dbc`` and the ECU, not a property of the throttle body.

Wear and change during a run are faults, not parameters (``plant_emulator/etb/bench.py``):
``friction-scale:F@T`` (Coulomb and static friction times F from T on), ``preload-scale:F@T``
(spring preload times F) and ``friction-drift:F/S@T`` (both friction torques times
``F**((t - T)/S)`` from T on: a factor F every S seconds; ``F@T`` means S = 1).

All values sit inside the range of real automotive throttle bodies: the stall torque at 90 % duty
(Km * 0.9 * Vbat / Ra = 3.1 N m at the plate) is a few times the spring + friction load (about
0.9 N m), as on production bodies; no "super-motor".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

from canlayer.params import ParamSet, Rule, Value, integer, not_equal, real
from canlayer.timebase import TICK_S

#: Full mechanical travel, 0..100 % of position = 0..90 deg of plate angle.
TRAVEL_RAD = math.pi / 2.0

_GEOMETRY, _MECH, _FRICTION, _MOTOR, _SENSORS, _INTEGRATION = (
    "geometry", "mechanics", "friction", "motor and bridge", "sensors", "integration")

PLANT_PARAMS = ParamSet([
    # --- geometry
    real("travel_rad", "rad", TRAVEL_RAD, 0.5, 3.0, _GEOMETRY,
         "Full travel: 0..100 % of position = 0..90 deg of plate angle (pi/2), hard stops at "
         "both ends [ASSUMED]."),
    real("limp_home_pct", "%", 8.0, 1.0, 30.0, _GEOMETRY,
         "Limp-home (spring neutral) position, % of travel [ASSUMED: typical 6..10 deg of a "
         "90 deg body; 8 % = 7.2 deg]."),
    # --- mechanics
    real("plate_inertia", "kg m^2", 2.1e-3, 1e-5, 0.1, _MECH,
         "J_plate: plate + plate-side gear [LOH13]. The inertia at the plate is J = "
         "plate_inertia + gear_ratio^2 * rotor_inertia = 2.1e-3 + 20^2 * 3.2e-6 = 3.38e-3 "
         "kg m^2 (derived, not a parameter)."),
    real("rotor_inertia", "kg m^2", 3.2e-6, 1e-8, 1e-3, _MECH,
         "J_rotor: the motor rotor at the motor shaft [LOH13]; the gear reflects it to the "
         "plate with the ratio squared."),
    real("gear_ratio", "-", 20.0, 1.0, 100.0, _MECH,
         "N: motor turns per plate turn [LOH13]."),
    real("viscous", "N m s/rad", 0.0088, 0.0, 1.0, _MECH,
         "B: viscous friction at the plate [DV-E5]."),
    real("spring_k", "N m/rad", 0.087, 0.0, 2.0, _MECH,
         "k: return-spring stiffness about limp-home [DV-E5]."),
    real("spring_preload", "N m", 0.396, 0.0, 3.0, _MECH,
         "T_pre: spring preload; closes above limp-home, opens below it [DV-E5]. Fault "
         "preload-scale:F@T multiplies it by F from T on."),
    # --- friction
    real("coulomb", "N m", 0.284, 0.0, 3.0, _FRICTION,
         "Tc: Coulomb (sliding) friction [DV-E5]. Faults friction-scale:F@T and "
         "friction-drift:F/S@T multiply it (and static) during a run."),
    real("static", "N m", 1.3 * 0.284, 0.0, 4.0, _FRICTION,
         "Ts: static friction (breakaway) = 1.3 x coulomb by default, the ratio from [SEED] "
         "Fs/Fc = .45/.35 = 1.29; a file that changes coulomb should change it too "
         "(static >= coulomb)."),
    real("stribeck_vel", "rad/s", 0.7 / 100.0 * TRAVEL_RAD, 1e-4, 1.0, _FRICTION,
         "vs: Stribeck velocity, 0.7 %/s of travel = 0.011 rad/s. [SEED] printed \".7\" with "
         "the unit lost; the paper expresses position in % of travel everywhere, so we read "
         "%/s (read as deg/s it would be 0.0122 rad/s: the same order, far below working "
         "speeds either way)."),
    # --- DC motor + H-bridge [DV-E5]
    real("km", "N m/A", 0.383, 0.01, 2.0, _MOTOR,
         "Km: torque constant at the plate [DV-E5]."),
    real("kb", "V s/rad", 0.383, 0.01, 2.0, _MOTOR,
         "Kb: back-EMF constant at the plate (= Km in SI) [DV-E5]."),
    real("resistance", "ohm", 1.5, 0.1, 20.0, _MOTOR,
         "Ra: winding + bridge on-resistance [DV-E5]."),
    real("inductance", "H", 1.5e-3, 1e-5, 0.05, _MOTOR,
         "La [DV-E5]; La/Ra = 1 ms electrical time constant: a 1 kHz current loop is "
         "marginal, so the bench drives duty (voltage) directly."),
    real("v_bat", "V", 13.5, 6.0, 32.0, _MOTOR,
         "Battery, held constant [ASSUMED: charging system running]."),
    real("v_diode", "V", 0.7, 0.0, 2.0, _MOTOR,
         "Forward drop per freewheel diode; the open bridge clamps at -sign(i)(Vbat + 2 Vd)."),
    # --- sensors
    real("adc_vref", "V", 5.0, 1.0, 10.0, _SENSORS,
         "ADC reference = sensor supply [ASSUMED: ratiometric 5 V]; 12-bit counts (4095 at "
         "vref, fixed by the bus format)."),
    real("tps1_v_closed", "V", 0.5, 0.0, 10.0, _SENSORS,
         "TPS1 output at 0 %; TPS1 rises [ASSUMED: the usual 0.5..4.5 V pot band]."),
    real("tps1_v_open", "V", 4.5, 0.0, 10.0, _SENSORS, "TPS1 output at 100 %."),
    real("tps2_v_closed", "V", 4.5, 0.0, 10.0, _SENSORS,
         "TPS2 output at 0 %; TPS2 falls (opposite slope, for the ECU's plausibility check) "
         "[ASSUMED]."),
    real("tps2_v_open", "V", 0.5, 0.0, 10.0, _SENSORS, "TPS2 output at 100 %."),
    real("tps_noise_counts", "counts", 1.0, 0.0, 100.0, _SENSORS,
         "Sigma of the Gaussian ADC noise per sensor [ASSUMED]."),
    real("current_noise_a", "A", 0.010, 0.0, 1.0, _SENSORS,
         "Sigma of the Gaussian current-sense noise [ASSUMED]; sent as Q10 A in an int16."),
    # --- integration
    integer("substeps", "-", 10, 1, 100, _INTEGRATION,
            "Fixed substeps per 1 ms bench tick: 10 = 10 kHz, h = 0.1 ms = La/Ra / 10."),
], [
    Rule(("static", "coulomb"), lambda ts, tc: ts >= tc,
         "{static} must be at least {coulomb} (breakaway is above sliding friction)"),
    not_equal("tps1_v_closed", "tps1_v_open", "the sensor line needs a slope"),
    not_equal("tps2_v_closed", "tps2_v_open", "the sensor line needs a slope"),
    *(Rule((v, "adc_vref"), lambda x, vref: x <= vref,
           f"{{{v}}} must not exceed {{adc_vref}} (the ADC's full scale)")
      for v in ("tps1_v_closed", "tps1_v_open", "tps2_v_closed", "tps2_v_open")),
])
"""The ETB plant's declared parameters (``hil plant-params etb``)."""


@dataclass(frozen=True)
class EtbParams:
    """Typed parameter record of the ETB plant (SI, lumped to the plate shaft), built from the
    resolved values of :data:`PLANT_PARAMS` (``etb_params``), which declares each field's unit,
    range and source; ``DEFAULT_ETB`` is the default record."""

    # --- geometry
    travel_rad: float  # rad
    limp_home_pct: float  # % of travel
    # --- mechanics (the inertia at the plate is derived: ``inertia``)
    plate_inertia: float  # J_plate, kg m^2
    rotor_inertia: float  # J_rotor, kg m^2
    gear_ratio: float  # N
    viscous: float  # B, N m s/rad
    spring_k: float  # k, N m/rad
    spring_preload: float  # T_pre, N m
    # --- friction
    coulomb: float  # Tc, N m
    static: float  # Ts, N m (1.3 Tc by default)
    stribeck_vel: float  # vs, rad/s
    # --- DC motor + H-bridge
    km: float  # Km, N m/A
    kb: float  # Kb, V s/rad
    resistance: float  # Ra, ohm
    inductance: float  # La, H
    v_bat: float  # V
    v_diode: float  # V per freewheel diode
    # --- sensors
    adc_vref: float  # V
    tps1_v_closed: float  # V at 0 %
    tps1_v_open: float  # V at 100 %
    tps2_v_closed: float  # V at 0 %
    tps2_v_open: float  # V at 100 %
    tps_noise_counts: float  # sigma, counts
    current_noise_a: float  # sigma, A
    # --- integration
    substeps: int  # per bench tick
    # --- the bus's format (fixed by dbc/etb.dbc and the ECU: not plant parameters)
    adc_max: int = 4095  # counts at vref, 12-bit ADC
    current_q_bits: int = 10  # current sent as Q10 amperes in an int16 (LSB 1/1024 A)

    @property
    def inertia(self) -> float:
        """J, kg m^2, at the plate: ``plate_inertia + gear_ratio**2 * rotor_inertia``.

        The rotor turns N times faster than the plate, so its kinetic energy J_r (N w)^2 / 2
        appears at the plate as an inertia N^2 J_r; with the defaults 3.38e-3 kg m^2, of which
        the rotor is 38 %.
        """
        return self.plate_inertia + self.gear_ratio * self.gear_ratio * self.rotor_inertia

    @property
    def limp_home_rad(self) -> float:
        """Limp-home angle, rad."""
        return self.limp_home_pct / 100.0 * self.travel_rad

    @property
    def substep_s(self) -> float:
        """Substep length h = tick / substeps, s."""
        return TICK_S / self.substeps


#: The fields of :class:`EtbParams` that are the bus's format, not plant parameters.
BUS_FORMAT_FIELDS = ("adc_max", "current_q_bits")


def etb_params(values: Mapping[str, Value] | None = None) -> EtbParams:
    """The plant record from resolved values of :data:`PLANT_PARAMS` (all of them; None: the
    defaults). Resolve user input first: ``etb_params(PLANT_PARAMS.resolve(overrides))``."""
    vals = PLANT_PARAMS.defaults() if values is None else values
    return EtbParams(**{f.name: vals[f.name] for f in fields(EtbParams)
                        if f.name not in BUS_FORMAT_FIELDS})


DEFAULT_ETB = etb_params()
