"""Friction compensator: off, Coulomb ``Fc sign(v)`` or the Stribeck curve, in current units."""
# fxp: tick  (runs in the ECU tick: integer-only, width-checked in the test suite)

from __future__ import annotations

from dataclasses import dataclass

from firmware.common.fixedpoint import rshift_round

FRICTION_OFF = 0
FRICTION_COULOMB = 1
FRICTION_STRIBECK = 2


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
    """

    mode: int
    fc_q10: int
    fs_q10: int
    v_db_q8: int
    e_db_q8: int
    table_dx_log2: int
    stribeck_q15: tuple[int, ...]


def friction_comp(p: FrictionParams, v_meas_q8: int, v_ref_q8: int, e_q8: int) -> int:
    if p.mode == FRICTION_OFF:
        return 0
    if v_meas_q8 > p.v_db_q8 or v_meas_q8 < -p.v_db_q8:
        direction = 1 if v_meas_q8 > 0 else -1
        speed = v_meas_q8 if v_meas_q8 > 0 else -v_meas_q8
    else:
        speed = 0
        if v_ref_q8 > p.v_db_q8 or v_ref_q8 < -p.v_db_q8:
            direction = 1 if v_ref_q8 > 0 else -1
        elif e_q8 > p.e_db_q8 or e_q8 < -p.e_db_q8:
            direction = 1 if e_q8 > 0 else -1
        else:
            return 0
    if p.mode == FRICTION_COULOMB:
        return direction * p.fc_q10
    tab = p.stribeck_q15
    i = speed >> p.table_dx_log2
    if i >= len(tab) - 1:
        w = tab[-1]
    else:
        frac = speed - (i << p.table_dx_log2)
        w = tab[i] + rshift_round((tab[i + 1] - tab[i]) * frac, p.table_dx_log2)
    return direction * (p.fc_q10 + rshift_round((p.fs_q10 - p.fc_q10) * w, 15))
