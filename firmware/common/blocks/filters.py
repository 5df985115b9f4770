"""First-order filters in fixed point.

``lowpass_q15``: ``y += alpha * (x - y)`` with ``alpha = T / (tau + T)`` in Q15, the backward
Euler discretisation of ``tau * y' + y = x``. The state keeps ``FILT_EXTRA_BITS`` more fraction
bits than the signal so that small inputs are not lost to rounding (a plain Q15 IIR stalls as soon
as ``alpha * (x - y) < 1/2 LSB``, the classic fixed-point dead zone).

Widths: input and output I32, state I64 (an I32 signal with 8 extra bits; ``err * alpha`` is at
most 2^40 * 2^15 = 2^55, inside the 64-bit accumulator).
"""
# fxp: tick

from __future__ import annotations

from canlayer.intwidth import I32, I64
from firmware.common.fixedpoint import rshift_round, sat32

FILT_EXTRA_BITS = 8
# Smallest alpha for which the filter settles exactly on a constant input: below it the
# increment err*alpha/2**15 rounds to zero while the state is still up to 2**14/alpha state LSBs
# (more than 1/2 output LSB) away. With 8 extra bits that is alpha >= 129 (tau <= ~253 ms at
# 1 kHz); the calibration refuses slower filters instead of building a filter that stalls.
ALPHA_EXACT_MIN_Q15 = (1 << (14 - (FILT_EXTRA_BITS - 1))) + 1


def lowpass_init(x: I32) -> I64:
    """Filter state that outputs ``x`` at once (no start-up transient)."""
    return x << FILT_EXTRA_BITS


def lowpass_step(state: I64, x: I32, alpha_q15: I32) -> I64:
    """One step of the first-order low-pass; returns the new state (read it with lowpass_out)."""
    err: I64 = (x << FILT_EXTRA_BITS) - state
    return state + rshift_round(err * alpha_q15, 15)


def lowpass_out(state: I64) -> I32:
    """Filter output in the input's format, rounded half up and saturated to 32 bit."""
    return sat32(rshift_round(state, FILT_EXTRA_BITS))
