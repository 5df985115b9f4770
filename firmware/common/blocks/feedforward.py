"""Dynamic feed-forward of an identified second-order plant: ``J a + B v`` in current units."""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I32
from firmware.common.fixedpoint import add_sat, mul_q


@dataclass(frozen=True, slots=True)
class InertiaFfParams:
    """Dynamic feed-forward ``i = J a + B v`` of the identified linear part ``G_th``."""

    j_q24: I32  # A/(%/s^2) Q24
    b_q24: I32  # A/(%/s) Q24


def inertia_ff(p: InertiaFfParams, v_q8: I32, a_q0: I32) -> I32:
    """Current (A Q10) for reference velocity ``v_q8`` (%/s Q8) and acceleration ``a_q0``."""
    return add_sat(mul_q(p.j_q24, a_q0, 14), mul_q(p.b_q24, v_q8, 22))
