"""Fixed-point primitives shared by every ECU target.

Everything the control tick calls is built from these functions. They work on Python ``int``
only and never produce a float.

Conventions (one place, used everywhere):

* A signal ``x`` in format Qn stores ``raw = phys * 2**n``; names carry the format:
  ``pos_pct_q8`` is a position in percent times 256, ``i_a_q10`` a current in amperes times
  1024, ``duty_q15`` a duty cycle times 32768. Bus-side integers end in ``_raw``.
* **Rounding rule: round half up** (ties go towards +infinity), implemented as an arithmetic
  right shift of ``x + 2**(s-1)``: ``rshift_round(x, s) == floor(x / 2**s + 1/2)``. It is the
  rule of every shift, multiply and divide below; there is no other rounding in the firmware.
  (cantools rounds half to even when it scales, Python's ``round`` likewise; the firmware never
  relies on either.)
* **Saturation policy:** results are clamped to the signed width of their container (32 bit
  unless a narrower width is asked for) instead of wrapping, as ARM ``QADD``/``SSAT`` do.
  Accumulators are 64 bit (``sat64``) where a product of two 32-bit values is summed.
"""

from __future__ import annotations

INT16_MIN = -(1 << 15)
INT16_MAX = (1 << 15) - 1
INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1
INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1
UINT16_MAX = (1 << 16) - 1

Q8_ONE = 1 << 8
Q10_ONE = 1 << 10
Q15_ONE = 1 << 15
Q16_ONE = 1 << 16


def sat(x: int, lo: int, hi: int) -> int:
    """Clamp ``x`` into ``[lo, hi]``."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def sat_bits(x: int, bits: int) -> int:
    """Clamp ``x`` into the range of a signed ``bits``-wide integer."""
    hi = (1 << (bits - 1)) - 1
    lo = -hi - 1
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def sat16(x: int) -> int:
    if x < INT16_MIN:
        return INT16_MIN
    if x > INT16_MAX:
        return INT16_MAX
    return x


def sat32(x: int) -> int:
    if x < INT32_MIN:
        return INT32_MIN
    if x > INT32_MAX:
        return INT32_MAX
    return x


def sat64(x: int) -> int:
    if x < INT64_MIN:
        return INT64_MIN
    if x > INT64_MAX:
        return INT64_MAX
    return x


def add_sat(a: int, b: int, bits: int = 32) -> int:
    """Saturating ``a + b`` in a signed ``bits``-wide container."""
    return sat_bits(a + b, bits)


def sub_sat(a: int, b: int, bits: int = 32) -> int:
    """Saturating ``a - b`` in a signed ``bits``-wide container."""
    return sat_bits(a - b, bits)


def rshift_round(x: int, s: int) -> int:
    """``x / 2**s`` rounded half up; ``s == 0`` returns ``x``; negative ``s`` shifts left."""
    if s > 0:
        return (x + (1 << (s - 1))) >> s
    if s < 0:
        return x << -s
    return x


def mul_q(a: int, b: int, shift: int, bits: int = 32) -> int:
    """Saturating ``a * b / 2**shift`` rounded half up.

    The product is formed exactly (a 64-bit multiply on the target) before the shift, so the only
    error is the final rounding: at most 1/2 LSB.
    """
    return sat_bits(rshift_round(a * b, shift), bits)


def div_round(num: int, den: int, bits: int = 32) -> int:
    """Saturating ``num / den`` rounded half up (``den`` may be negative, never zero).

    ``den == 0`` gives the saturated value with the sign of ``num`` (0 for ``num == 0``), the
    defined safe result an ECU's division routine returns instead of trapping.
    """
    if den == 0:
        if num == 0:
            return 0
        return sat_bits(INT64_MAX if num > 0 else INT64_MIN, bits)
    if den < 0:
        num, den = -num, -den
    return sat_bits((2 * num + den) // (2 * den), bits)


def requant(x: int, q_from: int, q_to: int, bits: int = 32) -> int:
    """Change the format of ``x`` from Q``q_from`` to Q``q_to`` (rounded half up, saturated)."""
    return sat_bits(rshift_round(x, q_from - q_to), bits)


def sign(x: int) -> int:
    """-1, 0 or +1."""
    if x > 0:
        return 1
    if x < 0:
        return -1
    return 0


def abs_sat(x: int, bits: int = 32) -> int:
    """``|x|`` saturated (``|INT_MIN|`` does not fit, as on the target)."""
    return sat_bits(-x if x < 0 else x, bits)


def lerp_table(x: int, x0: int, dx_log2: int, table: tuple[int, ...]) -> int:
    """Piecewise-linear lookup on an equally spaced axis ``x0 + i * 2**dx_log2``.

    Outside the axis the end values hold (no extrapolation). Interpolation rounds half up.
    """
    if x <= x0:
        return table[0]
    i = (x - x0) >> dx_log2
    if i >= len(table) - 1:
        return table[-1]
    frac = (x - x0) - (i << dx_log2)
    y0 = table[i]
    return y0 + rshift_round((table[i + 1] - y0) * frac, dx_log2)



def isqrt(n: int) -> int:
    """Floor of the square root of ``n >= 0`` (Newton's iteration on integers; 0 for n <= 0).

    Integer-only so the tick can use it (the target would use a CLZ-seeded loop).
    """
    if n <= 0:
        return 0
    x = 1 << ((n.bit_length() + 1) >> 1)
    while True:
        y = (x + n // x) >> 1
        if y >= x:
            return x
        x = y
