"""canlayer.e2e (AUTOSAR profile 5): CRC against cantools, corruption detection, the counter
window, and the measured acceptance of random and replayed frames."""

from __future__ import annotations

import ast
import math
import random
from pathlib import Path

import crccheck  # cantools' own CRC library
import pytest
from cantools.autosar.end_to_end import check_profile5_crc, compute_profile5_crc
from hypothesis import given
from hypothesis import strategies as st

from canlayer import e2e
from canlayer.e2e import (
    COUNTER_MASK,
    E2E_BAD_CRC,
    E2E_OK,
    E2E_REPEATED,
    E2E_WRONGSEQUENCE,
    LOST_CAP,
    E2eLayout,
    E2ERxState,
    crc16_ccitt_false,
    crc16_profile5,
    e2e_check,
    e2e_reset,
    protect,
)

DATA_ID = 0x20
LAYOUT = E2eLayout(DATA_ID)
payloads = st.binary(min_size=4, max_size=8)  # cantools computes profile 5 from 4 bytes on
data_ids = st.integers(0, 0xFFFF)


def _frame(counter: int, data_id: int = DATA_ID, body: bytes = b"\x5a\xa5\x12\x34\x56") -> bytes:
    payload = bytearray(b"\x00\x00\x00" + body)
    protect(payload, counter, E2eLayout(data_id))
    return bytes(payload)


def _bad(counter: int) -> bytes:
    """A frame whose CRC fails (one bit of the CRC flipped)."""
    f = bytearray(_frame(counter))
    f[0] ^= 0x01
    return bytes(f)


def _check(state: E2ERxState, frame: bytes) -> int:
    return e2e_check(state, frame, LAYOUT)


def test_module_is_integer_only() -> None:
    """The control tick runs this code: no float literal, no true division, no float imports."""
    tree = ast.parse(Path(e2e.__file__).read_text())
    for node in ast.walk(tree):
        assert not (isinstance(node, ast.Constant) and isinstance(node.value, float)), node.lineno
        assert not isinstance(node, ast.Div), node.lineno
        if isinstance(node, ast.Name):
            assert node.id not in {"float", "round"}, node.lineno
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
            assert all(n in ("__future__", "canlayer.intwidth") for n in names), names


# ------------------------------------------------------------------------------ the CRC
def test_crc16_ccitt_false_check_value() -> None:
    """Catalogue check value of CRC-16/CCITT-FALSE (reveng CRC-16/IBM-3740: check=0x29b1)."""
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crccheck.crc.Crc16Autosar().calc(b"123456789") == 0x29B1  # the same CRC in cantools
    assert len(e2e.CRC16_TABLE) == 256
    assert e2e.CRC16_TABLE[1] == e2e.CRC16_POLY  # one bit through the loop is the polynomial
    assert crc16_ccitt_false(b"") == 0xFFFF


@given(payloads, data_ids)
def test_crc_matches_cantools_profile5(payload: bytes, data_id: int) -> None:
    assert crc16_profile5(payload, data_id) == compute_profile5_crc(payload, data_id)


@given(st.binary(max_size=8), data_ids)
def test_the_two_byte_steps_give_the_byte_wise_crc(payload: bytes, data_id: int) -> None:
    """crc16_profile5 steps two bytes at a time (CRC16_TABLE2): the byte-wise CRC of the same
    bytes, odd lengths and frames shorter than the CRC field included."""
    tail = payload[2:] + bytes([data_id & 0xFF, data_id >> 8])
    assert crc16_profile5(payload, data_id) == crc16_ccitt_false(tail)
    assert len(e2e.CRC16_TABLE2) == 1 << 16


@given(st.binary(min_size=3, max_size=3), data_ids)
def test_crc_of_a_header_only_frame_matches_cantools_computation(payload: bytes,
                                                                 data_id: int) -> None:
    """cantools refuses frames under 4 bytes; its computation on its CRC library agrees."""
    crc = crccheck.crc.Crc16Autosar().calc(payload[2:], initvalue=0xFFFF)
    crc = crccheck.crc.Crc16Autosar().calc(bytes([data_id & 0xFF]), initvalue=crc)
    crc = crccheck.crc.Crc16Autosar().calc(bytes([data_id >> 8]), initvalue=crc)
    assert crc16_profile5(payload, data_id) == crc
    assert compute_profile5_crc(payload, data_id) is None


@given(st.binary(min_size=3, max_size=8), data_ids, st.integers(0, COUNTER_MASK))
def test_protect_writes_counter_and_crc_keeps_the_rest(payload: bytes, data_id: int,
                                                       counter: int) -> None:
    frame = bytearray(payload)
    protect(frame, counter, E2eLayout(data_id))
    assert frame[2] == counter
    assert frame[3:] == payload[3:]
    assert frame[0] | frame[1] << 8 == crc16_profile5(frame, data_id)  # little-endian
    if len(frame) >= 4:
        assert check_profile5_crc(bytes(frame), data_id) is True
    assert e2e_check(E2ERxState(), frame, E2eLayout(data_id)) == E2E_OK


@given(st.binary(min_size=3, max_size=8), data_ids, st.data())
def test_up_to_three_bit_errors_are_always_detected(payload: bytes, data_id: int,
                                                    data: st.DataObject) -> None:
    """CRC-16/CCITT has Hamming distance 4 far beyond 8-byte frames (+ 2 data-id bytes)."""
    frame = bytearray(payload)
    protect(frame, 0, E2eLayout(data_id))
    n_bits = 8 * len(frame)
    bits = data.draw(st.sets(st.integers(0, n_bits - 1), min_size=1, max_size=3))
    for bit in bits:
        frame[bit >> 3] ^= 1 << (bit & 7)
    state = E2ERxState()
    assert e2e_check(state, frame, E2eLayout(data_id)) == E2E_BAD_CRC
    assert state.last_counter == -1


def test_wrong_data_id_rejected_low_or_high_byte() -> None:
    frame = _frame(3, 0x0020)
    assert e2e_check(E2ERxState(), frame, E2eLayout(0x0021)) == E2E_BAD_CRC
    assert e2e_check(E2ERxState(), frame, E2eLayout(0x0120)) == E2E_BAD_CRC
    assert e2e_check(E2ERxState(), frame, E2eLayout(0x0020)) == E2E_OK


def test_short_frame_is_bad_crc() -> None:
    assert _check(E2ERxState(), b"\xff\xff") == E2E_BAD_CRC


def test_protect_refuses_out_of_range_counter_and_short_frames() -> None:
    for counter in (-1, COUNTER_MASK + 1):
        with pytest.raises(ValueError, match="counter"):
            protect(bytearray(4), counter, LAYOUT)
    with pytest.raises(ValueError, match="header"):
        protect(bytearray(2), 0, LAYOUT)
    with pytest.raises(ValueError, match="16 bits"):
        E2eLayout(0x10000)


# ------------------------------------------------------------------------------ the window
def test_in_order_sequence_accepted_across_the_255_to_0_wrap() -> None:
    state = E2ERxState()
    for k in range(600):
        assert _check(state, _frame(k & 0xFF)) == E2E_OK, k
    assert state.n_ok == 600 and state.rejected() == 0
    assert state.last_counter == 599 & 0xFF


def test_first_frame_after_reset_accepted_with_any_counter() -> None:
    state = E2ERxState()
    assert _check(state, _frame(200)) == E2E_OK
    e2e_reset(state)
    assert (state.last_counter, state.lost) == (-1, 0)
    assert _check(state, _frame(7)) == E2E_OK
    assert state.n_ok == 2


def test_repeated_counter_rejected_and_sequence_kept() -> None:
    state = E2ERxState()
    assert _check(state, _frame(255)) == E2E_OK
    assert _check(state, _frame(255, body=b"\x01\x02\x03\x04\x05")) == E2E_REPEATED
    assert state.last_counter == 255
    assert _check(state, _frame(0)) == E2E_OK  # across the wrap
    assert (state.n_ok, state.n_repeated) == (2, 1)


@pytest.mark.parametrize("start", [10, 252])  # 252: the gap crosses 255 -> 0
@pytest.mark.parametrize("n_bad", range(1, LOST_CAP + 1))
def test_frames_lost_to_crc_errors_are_accepted_up_to_the_cap(start: int, n_bad: int) -> None:
    """A burst of up to LOST_CAP corrupted frames costs only its own frames."""
    state = E2ERxState()
    assert _check(state, _frame(start)) == E2E_OK
    for i in range(n_bad):
        assert _check(state, _bad((start + 1 + i) & 0xFF)) == E2E_BAD_CRC
    assert state.lost == n_bad
    assert _check(state, _frame((start + 1 + n_bad) & 0xFF)) == E2E_OK
    assert (state.n_ok_some_lost, state.lost) == (1, 0)
    assert _check(state, _frame((start + 2 + n_bad) & 0xFF)) == E2E_OK


def test_the_window_is_one_plus_the_crc_errors_seen() -> None:
    state = E2ERxState()
    assert _check(state, _frame(40)) == E2E_OK
    for _ in range(2):
        assert _check(state, _bad(41)) == E2E_BAD_CRC
    assert _check(state, _frame(42)) == E2E_OK  # delta 2 <= 1 + 2: fewer lost than allowed
    assert _check(state, _bad(43)) == E2E_BAD_CRC
    assert _check(state, _frame(46)) == E2E_WRONGSEQUENCE  # delta 4 > 1 + 1
    assert (state.last_counter, state.candidate) == (42, 46)  # remembered, not followed yet


def test_a_burst_longer_than_the_cap_costs_one_more_frame_then_resynchronises() -> None:
    state = E2ERxState()
    assert _check(state, _frame(100)) == E2E_OK
    n_bad = LOST_CAP + 1
    for i in range(n_bad):
        assert _check(state, _bad(101 + i)) == E2E_BAD_CRC
    assert state.lost == LOST_CAP  # saturates
    assert _check(state, _frame(101 + n_bad)) == E2E_WRONGSEQUENCE
    assert (state.last_counter, state.candidate) == (100, 101 + n_bad)
    assert _check(state, _frame(102 + n_bad)) == E2E_OK  # continues the candidate: resync
    assert (state.n_bad_crc, state.n_wrong_sequence, state.n_ok) == (n_bad, 1, 2)
    assert (state.last_counter, state.candidate, state.n_resync) == (102 + n_bad, -1, 1)


def test_a_gap_without_crc_errors_is_a_wrong_sequence_then_resynchronised() -> None:
    state = E2ERxState()
    assert _check(state, _frame(254)) == E2E_OK
    assert _check(state, _frame(1)) == E2E_WRONGSEQUENCE  # 255 and 0 lost unseen
    assert state.candidate == 1
    assert _check(state, _frame(2)) == E2E_OK
    assert (state.n_ok, state.n_wrong_sequence, state.n_resync) == (2, 1, 1)


def test_a_repeat_and_a_wrong_sequence_keep_the_window_of_the_sequence() -> None:
    state = E2ERxState()
    assert _check(state, _frame(5)) == E2E_OK
    assert _check(state, _bad(6)) == E2E_BAD_CRC
    assert _check(state, _frame(5)) == E2E_REPEATED  # the reference frame is still 5
    assert state.lost == 1
    assert _check(state, _frame(7)) == E2E_OK  # frame 6 lost to its CRC
    assert _check(state, _bad(8)) == E2E_BAD_CRC
    assert _check(state, _frame(200)) == E2E_WRONGSEQUENCE  # a foreign frame in between
    assert state.lost == 1  # frame 8's loss still explains the gap to 9
    assert _check(state, _frame(202)) == E2E_WRONGSEQUENCE  # continues neither 7 nor 200
    assert _check(state, _frame(9)) == E2E_OK  # the sequence goes on as if nothing happened
    assert (state.n_ok_some_lost, state.n_resync) == (2, 0)


def test_a_lone_foreign_frame_costs_only_itself() -> None:
    """The weak point of storing the counter of a wrong sequence (AUTOSAR P05): one injected or
    replayed CRC-valid frame made the genuine frame after it a wrong sequence too."""
    state = E2ERxState()
    for k in range(10, 20):
        assert _check(state, _frame(k)) == E2E_OK
        assert _check(state, _frame((k + 77) & 0xFF)) == E2E_WRONGSEQUENCE  # foreign
    assert (state.n_ok, state.n_wrong_sequence, state.n_resync) == (10, 10, 0)
    assert state.last_counter == 19


def test_a_foreign_pair_with_consecutive_counters_resynchronises_and_is_counted() -> None:
    """What the candidate rule cannot stop: two foreign frames that continue each other look
    like a sender that jumped. It is counted (``n_resync``); the genuine sender then takes the
    sequence back the same way."""
    state = E2ERxState()
    assert _check(state, _frame(10)) == E2E_OK
    assert _check(state, _frame(100)) == E2E_WRONGSEQUENCE
    assert _check(state, _frame(101)) == E2E_OK  # the foreign pair is followed
    assert _check(state, _frame(11)) == E2E_WRONGSEQUENCE
    assert _check(state, _frame(12)) == E2E_OK
    assert state.n_resync == 2


def test_a_repeated_counter_with_other_content_is_a_conflict() -> None:
    state = E2ERxState()
    first = _frame(30)
    assert _check(state, first) == E2E_OK
    assert _check(state, first) == E2E_REPEATED  # the same frame again: a duplicate
    assert state.n_conflict == 0
    other = _frame(30, body=b"\x00\x00\x00\x00\x01")
    assert _check(state, other) == E2E_REPEATED
    assert (state.n_repeated, state.n_conflict) == (2, 1)
    assert state.conflict_crc == other[0] | other[1] << 8
    assert state.last_crc == first[0] | first[1] << 8  # the accepted one is kept


def test_counts_saturate_at_u16_max() -> None:
    state = E2ERxState()
    state.n_ok = state.n_bad_crc = state.n_repeated = state.n_wrong_sequence = 65533
    state.n_conflict = state.n_resync = 65534
    for _ in range(3):
        e2e_reset(state)
        assert _check(state, _frame(0)) == E2E_OK
        assert _check(state, _frame(0)) == E2E_REPEATED
        assert _check(state, _frame(5)) == E2E_WRONGSEQUENCE
        assert _check(state, _frame(6)) == E2E_OK  # resync
        assert _check(state, _frame(6, body=b"\x01" * 5)) == E2E_REPEATED  # conflict
        assert _check(state, b"\x00\x00\x00") == E2E_BAD_CRC
    assert (state.n_ok, state.n_bad_crc, state.n_repeated,
            state.n_wrong_sequence) == (65535,) * 4
    assert (state.n_conflict, state.n_resync) == (65535,) * 2


# ------------------------------------------------------------------------------ measured
TRIALS = 16384


def _within(hits: int, p: float, n: int = TRIALS) -> bool:
    """``hits`` of ``n`` is within 5 standard deviations of the rate ``p``."""
    return abs(hits - n * p) <= 5 * math.sqrt(n * p * (1 - p))


@pytest.mark.parametrize("n_bad", [0, 3, LOST_CAP + 4])
def test_random_crc_valid_frames_are_accepted_only_inside_the_window(n_bad: int) -> None:
    """A CRC-valid frame with a random counter and content, after ``n_bad`` bad-CRC frames:
    accepted with probability (1 + min(n_bad, LOST_CAP)) / 256 (the old 4-bit layout let 15 of
    16 through after a long burst)."""
    rng = random.Random(5 + n_bad)
    bad = [_bad(k) for k in range(n_bad)]
    hits = 0
    for _ in range(TRIALS):
        state = E2ERxState()
        _check(state, _frame(rng.randrange(256)))
        for f in bad:
            _check(state, f)
        hits += _check(state, _frame(rng.randrange(256), body=rng.randbytes(5))) == E2E_OK
    p = (1 + min(n_bad, LOST_CAP)) / 256
    assert _within(hits, p), (hits, TRIALS * p)
    assert hits / TRIALS <= (1 + LOST_CAP) / 256 * 1.25


@pytest.mark.parametrize("n_bad", [0, LOST_CAP])
def test_replayed_frames_are_accepted_only_inside_the_window(n_bad: int) -> None:
    """A replay of a frame from earlier in the stream (age 0..1023 frames behind the last
    accepted one, uniform) after ``n_bad`` corrupted frames: accepted only when its counter
    falls in the window, (1 + n_bad) / 256 of the ages (255, 511, ... with no CRC errors)."""
    rng = random.Random(11 + n_bad)
    stream = [_frame(k & 0xFF, body=rng.randbytes(5)) for k in range(4096)]
    hits = 0
    for _ in range(TRIALS):
        state = E2ERxState()
        i_last = rng.randrange(1024, 4096 - n_bad)
        _check(state, stream[i_last])
        for i in range(n_bad):
            _check(state, _bad((i_last + 1 + i) & 0xFF))
        age = rng.randrange(1024)
        hits += _check(state, stream[i_last - age]) == E2E_OK
    p = (1 + n_bad) / 256
    assert _within(hits, p), (hits, TRIALS * p)
