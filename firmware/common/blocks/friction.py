"""Friction compensator: off, Coulomb ``Fc sign(v)``, the Stribeck curve, or the Stribeck curve
with estimated Fc and Fs (adaptive, ``firmware/etb/adapt.py``), in current units."""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I16, I32, I64, U8
from firmware.common.blocks.filters import lowpass_step
from firmware.common.fixedpoint import lerp_table, rshift_round

FRICTION_OFF = 0
FRICTION_COULOMB = 1
FRICTION_STRIBECK = 2
FRICTION_ADAPTIVE = 3
FRICTION_MODES = ("off", "coulomb", "stribeck", "adaptive")  # labels by value (enum, CLI)


@dataclass(frozen=True, slots=True)
class FrictionParams:
    """Friction compensator, in current units (A Q10).

    ``mode``: FRICTION_OFF, FRICTION_COULOMB (``Fc*sign(v)``) or FRICTION_STRIBECK
    (``[Fc + (Fs-Fc) exp(-(v/vs)^2)] sign(v)``, the exponential from ``stribeck_q15``, a table
    over ``|v|`` with spacing ``2**table_dx_log2`` (%/s Q8) computed at calibration time).
    ``v_db_q8``: velocity dead band. Inside it the measured velocity is treated as zero (noise
    on sign(v) would otherwise chatter and, for the estimator, bias Fc: seed section 4.3); the
    direction then comes from the planned motion (reference velocity beyond ``v_db_q8``), else
    from the position error beyond ``e_db_q8``, else there is no compensation.

    Inside the dead band the Stribeck curve is evaluated at the planned plate velocity, not at
    zero. The curve has fallen to Fc by 3 vs = 2.1 %/s, and the measured velocity cannot
    resolve that: the default dead band (20 %/s) is about 29 vs, and the estimate's noise
    alone is 3 vs (sigma 2.1 %/s at rest with 1-count TPS noise). The plan is noise-free and
    does resolve it. The plate follows the plan through the designed closed loop
    ``wc/(s + wc)``, so the ECU feeds in ``v_ref`` through that lag (``plan_alpha_q15`` =
    T/(1/wc + T), see ``plate_velocity_step``). The raw ``v_ref`` leads the plate by about
    1/wc = 16 ms: at a sine reversal it crosses the Stribeck region while the plate still moves
    faster than the dead band, so the curve would never act.
    """

    mode: U8
    fc_q10: I16
    fs_q10: I16
    v_db_q8: I32
    e_db_q8: I32
    table_dx_log2: U8
    stribeck_q15: tuple[I32, ...]
    plan_alpha_q15: I32


def plate_velocity_step(p: FrictionParams, state: I64, v_ref_q8: I32) -> I64:
    """Advance the planned plate velocity (filter state) by one tick: ``v_ref`` through the
    closed-loop lag. Read it with ``lowpass_out``; start it with ``lowpass_init(0)``."""
    return lowpass_step(state, v_ref_q8, p.plan_alpha_q15)


def friction_comp(p: FrictionParams, v_meas_q8: I32, v_ref_q8: I32, e_q8: I32,
                  v_plan_q8: I32 | None = None, fc_q10: I32 | None = None,
                  fs_q10: I32 | None = None) -> I32:
    """Compensation current (A Q10).

    ``v_plan_q8``: the planned plate velocity (%/s Q8) at which the Stribeck curve is
    evaluated while the measured velocity is inside the dead band. ``None`` means ``v_ref_q8``,
    a plate that follows the plan without lag. ``fc_q10``/``fs_q10``: the friction levels of
    the adaptive mode (the estimates); ``None``, and every other mode, use the calibration's.
    """
    if p.mode == FRICTION_OFF:
        return 0
    speed: I64  # |INT32_MIN| does not fit I32
    if v_meas_q8 > p.v_db_q8 or v_meas_q8 < -p.v_db_q8:
        direction = 1 if v_meas_q8 > 0 else -1
        speed = v_meas_q8 if v_meas_q8 > 0 else -v_meas_q8
    else:
        if v_ref_q8 > p.v_db_q8 or v_ref_q8 < -p.v_db_q8:
            direction = 1 if v_ref_q8 > 0 else -1
        elif e_q8 > p.e_db_q8 or e_q8 < -p.e_db_q8:
            direction = 1 if e_q8 > 0 else -1
        else:
            return 0
        v = v_ref_q8 if v_plan_q8 is None else v_plan_q8
        speed = v if v > 0 else -v
    fc: I32 = p.fc_q10
    fs: I32 = p.fs_q10
    if p.mode == FRICTION_ADAPTIVE and fc_q10 is not None and fs_q10 is not None:
        fc, fs = fc_q10, fs_q10
    if p.mode == FRICTION_COULOMB:
        return direction * fc
    w = lerp_table(speed, 0, p.table_dx_log2, p.stribeck_q15)  # exp(-(v/vs)^2), Q15
    return direction * (fc + rshift_round((fs - fc) * w, 15))
