"""Radix-2 FFT in fixed point, one stage per call, and the peaks of its power spectrum.

An ECU that needs a spectrum in a slow task runs the transform sliced: :func:`fft_load` copies
the window in bit-reversed order, then each activation runs one :func:`fft_stage` (``N / 2``
butterflies), so no activation pays for the whole transform (the winch's heave prediction runs
one stage per 100 ms task). Forward transform, no window function (rectangular: the narrowest
main lobe, which separates close wave modes best), no scaling between stages.

Formats: the input is any integer signal with ``|x| <= 2^15`` (the heave's m Q11 spans +-16 m);
the butterflies grow it by at most 2 per stage, so after ``log2 N`` stages ``|X| <= 2^(15 +
log2 N)``, within I32 for ``N <= 2^15`` (the calibration allows 256 points: ``|X| <= 2^23``).
Twiddles are Q14 (``cos`` and ``sin`` of ``2 pi k / N``, ``k < N / 2``); each product is formed
exactly in I64 and rounded once, half up. The power ``|X_k|^2`` is I64 (``<= 2^47``).

Integer-only: this module runs inside the ECU tick.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.intwidth import I32, I64, U8
from firmware.common.fixedpoint import div_round, rshift_round, sat

TWIDDLE_FRAC = 14
PEAK_FRAC = 8  # peak positions in bins, Q8 (1/256 bin)


@dataclass(frozen=True, slots=True)
class FftParams:
    log2n: U8
    cos_q14: tuple[I32, ...]  # cos(2 pi k / N), k < N / 2
    sin_q14: tuple[I32, ...]  # sin(2 pi k / N)
    bitrev: tuple[I32, ...]  # the bit-reversed index of each k < N


@dataclass(slots=True)
class FftState:
    re: list[int]
    im: list[int]
    stage: I32 = 0  # the next stage to run; log2n: the transform is complete


def fft_state(p: FftParams) -> FftState:
    n: I32 = 1 << p.log2n
    return FftState([0] * n, [0] * n, p.log2n)


def fft_load(p: FftParams, s: FftState, x: list[int]) -> None:
    """Start a transform of ``x`` (``N`` samples, ``|x| <= 2^15``): copied bit-reversed."""
    re = s.re
    im = s.im
    br = p.bitrev
    k: I32 = 0
    for v in x:
        re[br[k]] = v
        im[br[k]] = 0
        k += 1
    s.stage = 0


def fft_stage(p: FftParams, s: FftState) -> bool:
    """Run the next stage (``N / 2`` butterflies, decimation in time); True once the last one
    has run (then ``s.re``, ``s.im`` hold ``X_k``). A call after that changes nothing."""
    if s.stage >= p.log2n:
        return True
    n: I32 = 1 << p.log2n
    half: I32 = 1 << s.stage  # butterfly span
    step: I32 = n >> (s.stage + 1)  # twiddle index step
    re = s.re
    im = s.im
    cs = p.cos_q14
    sn = p.sin_q14
    j: I32 = 0
    while j < n:
        k: I32 = 0
        while k < half:
            a: I32 = j + k
            b: I32 = a + half
            c: I32 = cs[k * step]
            d: I32 = sn[k * step]
            # X_b * e^(-i theta) = (xr c + xi d) + i (xi c - xr d)
            tr: I32 = rshift_round(re[b] * c + im[b] * d, TWIDDLE_FRAC)
            ti: I32 = rshift_round(im[b] * c - re[b] * d, TWIDDLE_FRAC)
            re[b] = re[a] - tr
            im[b] = im[a] - ti
            re[a] = re[a] + tr
            im[a] = im[a] + ti
            k += 1
        j += half << 1
    s.stage += 1
    return s.stage >= p.log2n


def fft_power(s: FftState, k: I32) -> I64:
    """``|X_k|^2``."""
    return s.re[k] * s.re[k] + s.im[k] * s.im[k]


def fft_peaks(p: FftParams, s: FftState, count: I32, floor_log2: I32, k_min: I32) -> list[int]:
    """The ``count`` strongest local maxima of ``|X_k|`` over ``k_min <= k < N / 2`` (``k_min
    >= 1``), strongest
    first, each refined to ``bin * 2^8`` by Jacobsen's estimator ``delta = Re((X_{k-1} -
    X_{k+1}) / (2 X_k - X_{k-1} - X_{k+1}))`` (E. Jacobsen and P. Kootsookos, IEEE Signal
    Processing Magazine 24(3), 2007: nearly unbiased on the rectangular window, where a parabola
    through the magnitudes is biased towards the bin by up to a fifth of a bin); fewer if fewer
    maxima exceed ``2^-floor_log2`` of the strongest's power. Of two equal neighbours only the
    lower one counts."""
    half: I32 = 1 << (p.log2n - 1)
    pw: list[int] = [fft_power(s, k) for k in range(half + 1)]
    chosen: list[int] = []
    top: I64 = 0
    while len(chosen) < count:
        best: I32 = 0
        best_p: I64 = 0
        k: I32 = k_min
        while k < half:
            pk: I64 = pw[k]
            if pk > best_p and pk > pw[k - 1] and pk >= pw[k + 1] and k not in chosen:
                best, best_p = k, pk
            k += 1
        if best == 0 or (top > 0 and best_p < top >> floor_log2):
            break
        if top == 0:
            top = best_p
        chosen.append(best)
    out: list[int] = []
    re = s.re
    im = s.im
    for k in chosen:
        # |X| <= 2^23: the numerator and denominator parts below 2^25, their products 2^51
        nr: I64 = re[k - 1] - re[k + 1]
        ni: I64 = im[k - 1] - im[k + 1]
        dr: I64 = 2 * re[k] - re[k - 1] - re[k + 1]
        di: I64 = 2 * im[k] - im[k - 1] - im[k + 1]
        frac: I32 = div_round((nr * dr + ni * di) << PEAK_FRAC, dr * dr + di * di)
        out.append((k << PEAK_FRAC) + sat(frac, -(1 << (PEAK_FRAC - 1)), 1 << (PEAK_FRAC - 1)))
    return out
