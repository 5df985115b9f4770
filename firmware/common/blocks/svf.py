"""Second-order state-variable low-pass: a filtered signal and its first two derivatives.

``Q(s) = wq^2 / (s^2 + 2 zeta wq s + wq^2)`` integrated per tick with the semi-implicit Euler
rule (velocity first, then position), in "per tick" units so the tick needs no ``T``::

    acc = c1 (u - x) - c2 d        c1 = (wq T)^2, c2 = 2 zeta wq T
    d  += acc                      (the filtered derivative, per tick)
    x  += d                        (the filtered signal)

``x``, ``d`` and ``acc`` are Q(s) u, T s Q(s) u and T^2 s^2 Q(s) u: the derivatives of a
filtered signal, never a difference of raw samples. Two signals through the same filter keep
their relative phase, which is what the friction observer relies on (seed eq. 7: ``Q`` on the
current path and on the position path). Unity gain at DC: a constant input ends with
``d = acc = 0``, ``x = u``.

Format: everything in Q24 of the input's unit (``u`` is given already shifted to Q24, e.g. a
position in % Q8 as ``pos_q8 << 16``). Widths: ``|u - x| < 2^34`` for any I16 Q8 or Q10 input
and its filter state, times ``c1 < 2^24`` (``wq T < 1``) is under 2^58; ``c2 d`` likewise.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I32, I64
from firmware.common.fixedpoint import rshift_round

SVF_FRAC = 24


@dataclass(frozen=True, slots=True)
class SvfParams:
    c1_q24: I32  # (wq T)^2
    c2_q24: I32  # 2 zeta wq T


@dataclass(slots=True)
class SvfState:
    x_q24: I64 = 0  # Q(s) u
    d_q24: I64 = 0  # T s Q(s) u, per tick
    acc_q24: I64 = 0  # T^2 s^2 Q(s) u, per tick^2 (the last step's increment of d)


def svf_reset(s: SvfState, u_q24: I64) -> None:
    """Start at rest on ``u`` (no start-up transient)."""
    s.x_q24 = u_q24
    s.d_q24 = 0
    s.acc_q24 = 0


def svf_step(p: SvfParams, s: SvfState, u_q24: I64) -> None:
    acc: I64 = rshift_round(p.c1_q24 * (u_q24 - s.x_q24), SVF_FRAC) \
        - rshift_round(p.c2_q24 * s.d_q24, SVF_FRAC)
    s.acc_q24 = acc
    s.d_q24 += acc
    s.x_q24 += s.d_q24
