"""Fixed-point primitives (firmware/common/fixedpoint.py) and the low-pass filter (filters.py).

Every property is checked against exact rational arithmetic (``fractions.Fraction``): the
firmware's rounding rule is *round half up*, ``floor(v + 1/2)``, and every result is clamped to
the signed range of its container instead of wrapping. The hand-computed sequences at the end pin
exact outputs at fixed inputs (PX4 style) so a change of rounding shows up as a changed number.
"""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canlayer import checked
from firmware.common.blocks.filters import (
    ALPHA_EXACT_MIN_Q15,
    FILT_EXTRA_BITS,
    lowpass_init,
    lowpass_out,
    lowpass_step,
)
from firmware.common.fixedpoint import (
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    INT64_MAX,
    INT64_MIN,
    add_sat,
    div_round,
    isqrt,
    lerp_table,
    mul_q,
    rshift_round,
    sat,
    sat16,
    sat32,
    sat_bits,
    sign,
    sub_sat,
)
from firmware.etb.calibration import CalibrationError, build_calibration

HALF = Fraction(1, 2)
BITS = st.sampled_from([8, 16, 32, 64])


def edgy(lo: int, hi: int) -> st.SearchStrategy[int]:
    """Integers of ``[lo, hi]`` with the extremes and their neighbours drawn often."""
    specials = [v for v in (lo, lo + 1, -1, 0, 1, hi - 1, hi) if lo <= v <= hi]
    return st.one_of(st.integers(lo, hi), st.sampled_from(specials))


I32 = edgy(INT32_MIN, INT32_MAX)
I64 = edgy(INT64_MIN, INT64_MAX)


def round_half_up(v: Fraction) -> int:
    """The firmware's rounding rule, computed exactly: floor(v + 1/2)."""
    return math.floor(v + HALF)


def rng(bits: int) -> tuple[int, int]:
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def clamp(x: int, bits: int) -> int:
    lo, hi = rng(bits)
    return min(max(x, lo), hi)


def test_the_primitives_run_width_checked() -> None:
    """The suite runs the tick code width-checked (tests/conftest.py): these tests exercise the
    checked primitives, so an input outside a declared width would be a WidthError here."""
    from firmware.common import fixedpoint

    assert checked.is_checked(fixedpoint)
    with pytest.raises(checked.WidthError, match="I64 parameter 'x' of rshift_round"):
        rshift_round(1 << 63, 1)
    with pytest.raises(checked.WidthError, match="I32 parameter 'a' of mul_q"):
        mul_q(1 << 31, 1, 0)
    checked.reset()


# --------------------------------------------------------------------------- rshift_round
@given(x=I64, s=st.integers(min_value=0, max_value=63))
def test_rshift_round_is_floor_of_x_over_2s_plus_half(x: int, s: int) -> None:
    """Exact on the whole I64 range, the top included: no x + 2**(s-1) that could overflow."""
    assert rshift_round(x, s) == round_half_up(Fraction(x, 1 << s))


def test_rshift_round_ties_go_up() -> None:
    # +1.5 -> 2, -1.5 -> -1, +2.5 -> 3, -2.5 -> -2 (not half-to-even, not half-away-from-zero)
    assert [rshift_round(v, 1) for v in (3, -3, 5, -5, 1, -1)] == [2, -1, 3, -2, 1, 0]
    assert rshift_round(-384, 8) == -1  # -1.5
    assert rshift_round(384, 8) == 2  # 1.5
    assert rshift_round(383, 8) == 1
    assert rshift_round(INT64_MAX, 1) == 1 << 62  # (2^63 - 1) / 2 = 2^62 - 1/2 -> 2^62


# --------------------------------------------------------------------------- mul_q
@given(a=I32, b=I32, shift=st.integers(min_value=0, max_value=62), bits=BITS)
def test_mul_q_is_exactly_rounded_and_saturated(a: int, b: int, shift: int, bits: int) -> None:
    exact = Fraction(a * b, 1 << shift)
    got = mul_q(a, b, shift, bits)
    lo, hi = rng(bits)
    assert lo <= got <= hi  # never wraps
    assert got == clamp(round_half_up(exact), bits)
    if lo <= round_half_up(exact) <= hi:
        assert abs(got - exact) <= HALF  # at most 1/2 LSB when not saturated
    else:
        assert got == (hi if exact > 0 else lo)  # saturates with the sign of the product


@given(a=I32, b=I32, shift=st.integers(min_value=0, max_value=31))
def test_mul_q_default_container_is_32_bit(a: int, b: int, shift: int) -> None:
    assert mul_q(a, b, shift) == clamp(round_half_up(Fraction(a * b, 1 << shift)), 32)


# --------------------------------------------------------------------------- div_round
DEN = edgy(-(1 << 62) + 1, (1 << 62) - 1).filter(lambda d: d != 0)


@given(num=I64, den=DEN, bits=BITS)
def test_div_round_is_exactly_rounded_and_saturated(num: int, den: int, bits: int) -> None:
    exact = Fraction(num, den)
    got = div_round(num, den, bits)
    if num == INT64_MIN and den < 0:  # -INT64_MIN does not fit: taken as INT64_MAX
        exact = Fraction(INT64_MAX, -den)
    assert got == clamp(round_half_up(exact), bits)
    lo, hi = rng(bits)
    if lo <= round_half_up(exact) <= hi:
        assert abs(got - exact) <= HALF


@given(num=I64, bits=BITS)
def test_div_round_by_zero_saturates_with_sign_of_num(num: int, bits: int) -> None:
    lo, hi = rng(bits)
    expected = 0 if num == 0 else (hi if num > 0 else lo)
    assert div_round(num, 0, bits) == expected


def test_div_round_hand_cases() -> None:
    assert div_round(5, 2) == 3  # 2.5 -> 3
    assert div_round(-5, 2) == -2  # -2.5 -> -2
    assert div_round(5, -2) == -2
    assert div_round(-5, -2) == 3
    assert div_round(7, 3) == 2
    assert div_round(8, 3) == 3
    assert div_round(7, 0) == INT32_MAX
    assert div_round(-7, 0, 16) == INT16_MIN
    assert div_round(0, 0) == 0
    assert div_round(1 << 40, 1) == INT32_MAX


# --------------------------------------------------------------------------- add/sub
@given(a=I32, b=I32)
def test_add_sub_sat_never_wrap(a: int, b: int) -> None:
    s = add_sat(a, b)
    d = sub_sat(a, b)
    assert s == clamp(a + b, 32)
    assert d == clamp(a - b, 32)
    # no wrap-around: the sign of the saturated result is the sign of the exact result
    assert sign(s) == sign(a + b)
    assert sign(d) == sign(a - b)


def test_add_sub_sat_edges() -> None:
    assert add_sat(INT32_MAX, 1) == INT32_MAX
    assert add_sat(INT32_MIN, -1) == INT32_MIN
    assert sub_sat(INT32_MIN, 1) == INT32_MIN
    assert sub_sat(0, INT32_MIN) == INT32_MAX


# --------------------------------------------------------------------------- sat
@given(x=I64, bits=BITS)
def test_sat_bits_clamps_to_signed_range(x: int, bits: int) -> None:
    lo, hi = rng(bits)
    got = sat_bits(x, bits)
    assert lo <= got <= hi
    assert got == (x if lo <= x <= hi else lo if x < lo else hi)


@given(x=I64)
def test_fixed_width_sat_helpers(x: int) -> None:
    assert sat16(x) == sat_bits(x, 16) == clamp(x, 16)
    assert sat32(x) == sat_bits(x, 32) == clamp(x, 32)
    assert sat(x, -7, 9) == min(max(x, -7), 9)
    assert sign(x) == (x > 0) - (x < 0)
    assert (INT16_MIN, INT16_MAX) == rng(16)


# --------------------------------------------------------------------------- isqrt
@given(n=edgy(0, INT64_MAX))
def test_isqrt_is_floor_sqrt_on_the_whole_i64_range(n: int) -> None:
    r = isqrt(n)
    assert r * r <= n < (r + 1) * (r + 1)
    assert r == math.isqrt(n)


@given(n=st.integers(min_value=0, max_value=(1 << 31) - 1))
def test_isqrt_exact_squares_and_neighbours(n: int) -> None:
    assert isqrt(n * n) == n
    if n > 0:
        assert isqrt(n * n - 1) == n - 1
    assert isqrt(n * n + 2 * n) == n  # (n+1)^2 - 1


@given(n=edgy(INT64_MIN, 0))
def test_isqrt_of_non_positive_is_zero(n: int) -> None:
    assert isqrt(n) == 0


# --------------------------------------------------------------------------- lerp_table
@st.composite
def tables(draw: st.DrawFn) -> tuple[int, int, tuple[int, ...]]:
    n = draw(st.integers(min_value=2, max_value=12))
    tab = tuple(draw(st.lists(st.integers(-(1 << 24), 1 << 24), min_size=n, max_size=n)))
    return draw(st.integers(-(1 << 20), 1 << 20)), draw(st.integers(0, 12)), tab


@given(t=tables(), data=st.data())
def test_lerp_table_between_points_is_exactly_rounded(t: tuple[int, int, tuple[int, ...]],
                                                      data: st.DataObject) -> None:
    x0, dx_log2, tab = t
    dx = 1 << dx_log2
    i = data.draw(st.integers(0, len(tab) - 2))
    frac = data.draw(st.integers(0, dx - 1))
    x = x0 + i * dx + frac
    exact = tab[i] + Fraction((tab[i + 1] - tab[i]) * frac, dx)
    got = lerp_table(x, x0, dx_log2, tab)
    assert got == round_half_up(exact)
    assert min(tab[i], tab[i + 1]) <= got <= max(tab[i], tab[i + 1])


@given(t=tables())
def test_lerp_table_hits_every_point(t: tuple[int, int, tuple[int, ...]]) -> None:
    x0, dx_log2, tab = t
    for i, y in enumerate(tab):
        assert lerp_table(x0 + (i << dx_log2), x0, dx_log2, tab) == y


@given(t=tables(), beyond=st.integers(0, 1 << 31))
def test_lerp_table_holds_at_both_ends(t: tuple[int, int, tuple[int, ...]], beyond: int) -> None:
    x0, dx_log2, tab = t
    x_last = x0 + ((len(tab) - 1) << dx_log2)
    assert lerp_table(x0 - beyond, x0, dx_log2, tab) == tab[0]
    assert lerp_table(x_last + beyond, x0, dx_log2, tab) == tab[-1]


def test_lerp_table_hand_case() -> None:
    tab = (0, 100, 50)
    # axis 10, 14, 18 (dx = 4)
    assert [lerp_table(x, 10, 2, tab) for x in range(8, 21)] == [
        0, 0, 0, 25, 50, 75, 100, 88, 75, 63, 50, 50, 50,
    ]  # 87.5 -> 88 and 62.5 -> 63: ties up


# --------------------------------------------------------------------------- low-pass filter
def run_to_rest(state: int, x: int, alpha_q15: int, max_steps: int = 200_000) -> int:
    """Step the filter on a constant input until the state stops moving; checks no overshoot."""
    target = x << FILT_EXTRA_BITS
    side = sign(target - state)
    for _ in range(max_steps):
        new = lowpass_step(state, x, alpha_q15)
        # backward Euler with alpha <= 1 approaches monotonically: never crosses the input
        assert sign(target - new) in (side, 0)
        if new == state:
            return state
        state = new
    raise AssertionError("filter still moving")


# The extra state bits remove the output dead zone for alpha_q15 >= 129: below that a state error
# of up to 2**14 / alpha (> 1/2 output LSB) rounds to a zero increment (the calibration refuses
# such filters).
ALPHA_EXACT_MIN = 129


@settings(max_examples=150, deadline=None)
@given(
    alpha=st.one_of(
        st.integers(ALPHA_EXACT_MIN, 1 << 15),
        st.sampled_from([ALPHA_EXACT_MIN, 130, 200, 1000, 16384, 32767, 32768]),
    ),
    x0=st.integers(-(1 << 22), 1 << 22),
    x=st.integers(-(1 << 22), 1 << 22),
)
def test_lowpass_converges_exactly_to_constant_input(alpha: int, x0: int, x: int) -> None:
    state = run_to_rest(lowpass_init(x0), x, alpha)
    assert lowpass_out(state) == x  # no fixed-point dead zone


@given(x=I32)
def test_lowpass_init_outputs_input_at_once(x: int) -> None:
    s = lowpass_init(x)
    assert lowpass_out(s) == x
    assert lowpass_step(s, x, 1000) == s  # at rest on a constant input


def test_default_calibration_filters_are_in_the_exact_region() -> None:
    cal = build_calibration()
    assert cal.vel_d.alpha_q15 >= ALPHA_EXACT_MIN
    assert cal.vel_fric.alpha_q15 >= ALPHA_EXACT_MIN


def test_calibration_refuses_filters_outside_the_exact_region() -> None:
    """A design that would need alpha_q15 = 59 (and stall) is refused with a clear error."""
    with pytest.raises(CalibrationError, match="too slow for the fixed-point filter"):
        build_calibration(
            {"pos_bandwidth_hz": 0.5, "pos_phase_margin_deg": 30.0, "pos_loop_delay_ms": 0.0}
        )
    assert ALPHA_EXACT_MIN == ALPHA_EXACT_MIN_Q15


@given(alpha=st.integers(16, ALPHA_EXACT_MIN - 1), x0=st.integers(-(1 << 12), 1 << 12),
       x=st.integers(-(1 << 12), 1 << 12))
@settings(max_examples=30, deadline=None)
def test_lowpass_residual_bounded_below_exact_region(alpha: int, x0: int, x: int) -> None:
    """Below the exact region the stall is bounded by 2**14/alpha state LSBs (documents size)."""
    state = run_to_rest(lowpass_init(x0), x, alpha)
    assert abs(state - (x << FILT_EXTRA_BITS)) <= Fraction(1 << 14, alpha)


def test_lowpass_hand_sequence_alpha_half() -> None:
    # alpha = 1/2, input 1000 from 0: state (Q8 extra) 128000, 192000, 224000, 240000, 248000,
    # 252000; outputs 500, 750, 875, 937.5 -> 938 (tie up), 968.75 -> 969, 984.375 -> 984.
    s = lowpass_init(0)
    outs = []
    states = []
    for _ in range(6):
        s = lowpass_step(s, 1000, 16384)
        states.append(s)
        outs.append(lowpass_out(s))
    assert states == [128000, 192000, 224000, 240000, 248000, 252000]
    assert outs == [500, 750, 875, 938, 969, 984]


def test_lowpass_hand_sequence_negative_quarter() -> None:
    # alpha = 1/4, input -3 (state target -768): increments -192, -144, -108, -81
    # states -192, -336, -444, -525 -> outputs -0.75 -> -1, -1.3125 -> -1, -1.73 -> -2, -2.05 -> -2
    s = lowpass_init(0)
    got = []
    for _ in range(4):
        s = lowpass_step(s, -3, 8192)
        got.append((s, lowpass_out(s)))
    assert got == [(-192, -1), (-336, -1), (-444, -2), (-525, -2)]
