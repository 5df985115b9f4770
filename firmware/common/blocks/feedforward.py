"""Dynamic feed-forward of an identified second-order plant: ``J a + B v`` in current units."""
# fxp: tick  (runs in the ECU tick: integer-only, width-checked in the test suite)

from __future__ import annotations

from dataclasses import dataclass

from firmware.common.fixedpoint import rshift_round


@dataclass(frozen=True, slots=True)
class InertiaFfParams:
    """Dynamic feed-forward ``i = J a + B v`` of the identified linear part ``G_th``."""

    j_q24: int  # A/(%/s^2) Q24
    b_q24: int  # A/(%/s) Q24


def inertia_ff(p: InertiaFfParams, v_q8: int, a_q0: int) -> int:
    return rshift_round(p.j_q24 * a_q0, 14) + rshift_round(p.b_q24 * v_q8, 22)
