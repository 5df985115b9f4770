"""Fixed-point primitives shared by every ECU target: the one rounding rule and saturation.

Everything the control tick computes with a product, a shift or a division goes through these
functions. They work on Python ``int`` only and never produce a float.

Conventions (one place):

* A signal ``x`` in format Qn stores ``raw = phys * 2**n``; names carry the format:
  ``pos_pct_q8`` is a position in percent times 256, ``i_a_q10`` a current in amperes times
  1024, ``duty_q15`` a duty cycle times 32768. Bus-side integers end in ``_raw``.
* **Widths** (``canlayer.intwidth``): every named value has a declared C width (``I16`` ..
  ``I64``, ``U8`` .. ``U64``; ``int`` is ``I32``), every expression is evaluated in a 64-bit
  accumulator. The test suite runs the tick code in the width-checked mode, which asserts both.
* **Rounding rule: round half up** (ties towards +infinity): ``rshift_round(x, s) ==
  floor(x / 2**s + 1/2)``, computed as ``(x >> s) + bit s-1 of x`` so that it cannot overflow
  the accumulator. It is the rule of every shift, multiply and divide below. Named exceptions
  (each floors on purpose, where it stands): ``isqrt`` (the integer square root is the floor by
  definition) and the two halvings in the reference shaper (``firmware/common/blocks/shaper.py``:
  the brakeable speed and the per-tick advance are kept conservative, never rounded up past
  what braking allows). cantools rounds half to even when it scales, Python's ``round``
  likewise; the firmware never relies on either.
* **Saturation policy:** a result is clamped to the signed width of its container (32 bit
  unless a narrower or wider one is asked for) instead of wrapping, as ARM ``QADD``/``SSAT``
  do. Products of two 32-bit values are formed exactly in 64 bits (``mul_q``) before the shift.
"""
# fxp: tick

from __future__ import annotations

from canlayer.intwidth import I32, I64, U32, WIDTH_RANGES

INT16_MIN, INT16_MAX = WIDTH_RANGES["I16"]
INT32_MIN, INT32_MAX = WIDTH_RANGES["I32"]
INT64_MIN, INT64_MAX = WIDTH_RANGES["I64"]
SIGNED_LIMITS = {8: WIDTH_RANGES["I8"], 16: WIDTH_RANGES["I16"], 32: WIDTH_RANGES["I32"],
                 64: WIDTH_RANGES["I64"]}

Q8_ONE = 1 << 8
Q10_ONE = 1 << 10
Q15_ONE = 1 << 15
Q16_ONE = 1 << 16


def sat(x: I64, lo: I64, hi: I64) -> I64:
    """Clamp ``x`` into ``[lo, hi]``."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def sat_bits(x: I64, bits: int) -> I64:
    """Clamp ``x`` into the range of a signed ``bits``-wide integer (8, 16, 32 or 64)."""
    lo: I64
    hi: I64
    lo, hi = SIGNED_LIMITS[bits]
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def sat16(x: I64) -> I32:
    if x < INT16_MIN:
        return INT16_MIN
    if x > INT16_MAX:
        return INT16_MAX
    return x


def sat32(x: I64) -> I32:
    if x < INT32_MIN:
        return INT32_MIN
    if x > INT32_MAX:
        return INT32_MAX
    return x


def add_sat(a: I32, b: I32) -> I32:
    """Saturating 32-bit ``a + b`` (``QADD``)."""
    return sat32(a + b)


def sub_sat(a: I32, b: I32) -> I32:
    """Saturating 32-bit ``a - b`` (``QSUB``)."""
    return sat32(a - b)


def rshift_round(x: I64, s: int) -> I64:
    """``x / 2**s`` rounded half up (``s >= 0``; ``s == 0`` returns ``x``).

    ``(x >> s) + ((x >> (s - 1)) & 1)``: the floor plus the first dropped bit, which is the
    rule's tie-up without the ``x + 2**(s-1)`` that could overflow at the top of I64.
    """
    if s > 0:
        return (x >> s) + ((x >> (s - 1)) & 1)
    return x


def mul_q(a: I32, b: I32, shift: int, bits: int = 32) -> I64:
    """Saturating ``a * b / 2**shift`` rounded half up.

    The product of two 32-bit values is formed exactly in 64 bits (a ``SMULL`` on the target)
    before the shift, so the only error is the final rounding: at most 1/2 LSB.
    """
    r: I64 = rshift_round(a * b, shift)
    lo: I64
    hi: I64
    lo, hi = SIGNED_LIMITS[bits]  # sat_bits(r, bits), without a second call per product
    if r < lo:
        return lo
    if r > hi:
        return hi
    return r


def div_round(num: I64, den: I64, bits: int = 32) -> I64:
    """Saturating ``num / den`` rounded half up (``den`` may be negative; ``|den| < 2**62``).

    ``den == 0`` gives the saturated value with the sign of ``num`` (0 for ``num == 0``), the
    defined safe result an ECU's division routine returns instead of trapping.
    """
    if den == 0:
        if num == 0:
            return 0
        lo: I64
        hi: I64
        lo, hi = SIGNED_LIMITS[bits]
        return hi if num > 0 else lo
    if den < 0:
        den = -den
        num = -num if num > INT64_MIN else INT64_MAX
    q: I64 = num // den  # floor
    r: I64 = num % den  # 0 <= r < den: no q * den, which could leave I64 near its ends
    if r + r >= den:
        q += 1
    lo, hi = SIGNED_LIMITS[bits]  # sat_bits(q, bits)
    if q < lo:
        return lo
    if q > hi:
        return hi
    return q


def sign(x: I64) -> int:
    """-1, 0 or +1."""
    if x > 0:
        return 1
    if x < 0:
        return -1
    return 0


def lerp_table(x: I64, x0: I64, dx_log2: int, table: tuple[int, ...]) -> I32:
    """Piecewise-linear lookup on an equally spaced axis ``x0 + i * 2**dx_log2``.

    Outside the axis the end values hold (no extrapolation). Interpolation rounds half up.
    """
    if x <= x0:
        return table[0]
    i: I64 = (x - x0) >> dx_log2  # x - x0 spans I64: an index beyond the table is fine
    if i >= len(table) - 1:
        return table[-1]
    frac = (x - x0) - (i << dx_log2)
    y0 = table[i]
    return y0 + rshift_round((table[i + 1] - y0) * frac, dx_log2)


def isqrt(n: I64) -> U32:
    """Floor of the square root of ``n`` (0 for ``n <= 0``): Newton's iteration on integers.

    The named exception to the rounding rule: an integer square root is the floor by definition
    (the target would use a CLZ-seeded loop).
    """
    if n <= 0:
        return 0
    x: I64 = 1 << ((n.bit_length() + 1) >> 1)
    while True:
        y: I64 = (x + n // x) >> 1
        if y >= x:
            return x
        x = y
