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

All values sit inside the range of real automotive throttle bodies: the stall torque at 90 % duty
(Km * 0.9 * Vbat / Ra = 3.1 N m at the plate) is a few times the spring + friction load (about
0.9 N m), as on production bodies; no "super-motor".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from canlayer.timebase import TICK_S

#: Full mechanical travel, 0..100 % of position = 0..90 deg of plate angle.
TRAVEL_RAD = math.pi / 2.0


@dataclass(frozen=True)
class EtbParams:
    """Frozen parameter set of the ETB plant (SI, lumped to the plate shaft)."""

    # --- geometry -------------------------------------------------------------------------
    travel_rad: float = TRAVEL_RAD  # rad; 0..100 % = 0..90 deg; hard stops at both ends [ASSUMED]
    limp_home_pct: float = 8.0  # % of travel; limp-home (spring neutral) [ASSUMED: typical
    #                             6..10 deg of a 90 deg body; 8 % = 7.2 deg]

    # --- mechanics -----------------------------------------------------------------------
    # Inertia at the plate J = J_plate + N^2 J_rotor = 2.1e-3 + 20^2 * 3.2e-6
    #                        = 2.1e-3 + 1.28e-3 = 3.38e-3 kg m^2 [LOH13]  (see ``inertia``)
    plate_inertia: float = 2.1e-3  # J_plate, kg m^2, plate + plate-side gear [LOH13]
    rotor_inertia: float = 3.2e-6  # J_rotor, kg m^2, motor rotor at the motor shaft [LOH13]
    gear_ratio: float = 20.0  # N, motor turns per plate turn [LOH13]
    # [DV-E5] below
    viscous: float = 0.0088  # B, N m s/rad
    spring_k: float = 0.087  # k, N m/rad, return-spring stiffness about limp-home
    spring_preload: float = 0.396  # T_pre, N m; closes above limp-home, opens below it

    # --- friction -------------------------------------------------------------------------
    coulomb: float = 0.284  # Tc, N m [DV-E5]
    static: float = 1.3 * 0.284  # Ts, N m = 1.3 * Tc; ratio from [SEED] Fs/Fc = .45/.35 = 1.29
    stribeck_vel: float = 0.7 / 100.0 * TRAVEL_RAD  # vs, rad/s = 0.7 %/s = 0.011 rad/s.
    # [SEED] printed ".7" with the unit lost. The paper expresses position in % of travel
    # everywhere (set point "5%", amplitude "5%", position axes in %), and its friction figure
    # plots speed in "[( )/s]", so we read %/s. (Read as deg/s it would be 0.0122 rad/s: the
    # same order, so the choice barely matters; either way vs is far below working speeds.)

    # --- DC motor + H-bridge [DV-E5] ------------------------------------------------------
    km: float = 0.383  # Km, N m/A, torque constant at the plate
    kb: float = 0.383  # Kb, V s/rad, back-EMF constant at the plate (= Km in SI)
    resistance: float = 1.5  # Ra, ohm (winding + bridge on-resistance)
    inductance: float = 1.5e-3  # La, H; La/Ra = 1 ms electrical time constant: a 1 kHz current
    #                              loop is marginal, so the bench drives duty (voltage) directly
    v_bat: float = 13.5  # V, battery, held constant [ASSUMED: charging system running]
    v_diode: float = 0.7  # V per freewheel diode; open bridge clamps at -sign(i)(Vbat + 2 Vd)

    # --- sensors --------------------------------------------------------------------------
    adc_vref: float = 5.0  # V, ADC reference = sensor supply [ASSUMED: ratiometric 5 V]
    adc_max: int = 4095  # counts at vref, 12-bit ADC
    tps1_v_closed: float = 0.5  # V at 0 %, TPS1 rises [ASSUMED: usual 0.5..4.5 V pot band]
    tps1_v_open: float = 4.5  # V at 100 %
    tps2_v_closed: float = 4.5  # V at 0 %, TPS2 falls (opposite slope for plausibility checks)
    tps2_v_open: float = 0.5  # V at 100 %
    tps_noise_counts: float = 1.0  # sigma of Gaussian ADC noise, counts, per sensor [ASSUMED]
    current_noise_a: float = 0.010  # sigma of Gaussian current-sense noise, A [ASSUMED]
    current_q_bits: int = 10  # current sent as Q10 amperes in an int16 (LSB 1/1024 A)

    # --- integration ----------------------------------------------------------------------
    substeps: int = 10  # fixed substeps per bench tick (canlayer.timebase, 1 ms): 10 kHz,
    #                     h = 0.1 ms = La/Ra / 10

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


DEFAULT_ETB = EtbParams()
