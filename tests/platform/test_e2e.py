"""canlayer.e2e (profile-2 layout): CRC against cantools, corruption detection, sequencing."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from canlayer import e2e
from canlayer.e2e import (
    E2E_BAD_CRC,
    E2E_OK,
    E2E_REPEATED,
    E2E_SKIPPED,
    E2eLayout,
    E2ERxState,
    crc8_autosar,
    crc8_profile2,
    e2e_check,
    e2e_reset,
    protect,
)

DATA_ID = 0x20
payloads = st.binary(min_size=2, max_size=8)
data_ids = st.integers(0, 255)


def _frame(counter: int, data_id: int = DATA_ID, body: bytes = b"\x00\x5a\xa5\x12") -> bytearray:
    payload = bytearray(b"\x00\x00" + body)
    protect(payload, counter, E2eLayout(data_id))
    return payload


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


def test_crc8_autosar_check_value() -> None:
    """Catalogue check value of CRC-8/AUTOSAR (reveng: check=0xdf)."""
    assert crc8_autosar(b"123456789") == 0xDF
    assert len(e2e.CRC8_TABLE) == 256


@given(payloads, data_ids)
def test_crc_matches_cantools(payload: bytes, data_id: int) -> None:
    assert crc8_profile2(payload, data_id) == compute_profile2_crc(payload, data_id)


@given(payloads, data_ids, st.integers(0, 15))
def test_protect_sets_counter_keeps_high_nibble(payload: bytes, data_id: int, counter: int) -> None:
    frame = bytearray(payload)
    protect(frame, counter, E2eLayout(data_id))
    assert frame[1] & 0x0F == counter
    assert frame[1] & 0xF0 == payload[1] & 0xF0
    assert frame[2:] == payload[2:]
    assert check_profile2_crc(bytes(frame), data_id)


@given(payloads, data_ids, st.data())
def test_single_bit_flip_detected(payload: bytes, data_id: int, data: st.DataObject) -> None:
    frame = bytearray(payload)
    protect(frame, 0, E2eLayout(data_id))
    bit = data.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit >> 3] ^= 1 << (bit & 7)
    state = E2ERxState()
    assert e2e_check(state, frame, E2eLayout(data_id)) == E2E_BAD_CRC
    assert state.last_counter == -1


def test_wrong_data_id_rejected() -> None:
    assert e2e_check(E2ERxState(), _frame(3, 0x20), E2eLayout(0x21)) == E2E_BAD_CRC


def test_in_order_sequence_accepted_across_wrap() -> None:
    state = E2ERxState()
    for k in range(40):
        assert e2e_check(state, _frame(k & 15), E2eLayout(DATA_ID)) == E2E_OK
    assert state.n_ok == 40
    assert state.last_counter == 39 & 15


def test_first_frame_after_reset_accepted_with_any_counter() -> None:
    state = E2ERxState()
    assert e2e_check(state, _frame(9), E2eLayout(DATA_ID)) == E2E_OK
    e2e_reset(state)
    assert state.last_counter == -1
    assert e2e_check(state, _frame(2), E2eLayout(DATA_ID)) == E2E_OK
    assert state.n_ok == 2


def test_repeated_counter_rejected() -> None:
    state = E2ERxState()
    assert e2e_check(state, _frame(4), E2eLayout(DATA_ID)) == E2E_OK
    assert e2e_check(state, _frame(4), E2eLayout(DATA_ID)) == E2E_REPEATED
    assert e2e_check(state, _frame(5), E2eLayout(DATA_ID)) == E2E_OK
    assert (state.n_ok, state.n_repeated) == (2, 1)


def test_skip_rejected_then_resynchronises() -> None:
    state = E2ERxState()
    assert e2e_check(state, _frame(14), E2eLayout(DATA_ID)) == E2E_OK
    assert e2e_check(state, _frame(1), E2eLayout(DATA_ID)) == E2E_SKIPPED  # 15 and 0 lost
    assert state.last_counter == 1
    assert e2e_check(state, _frame(2), E2eLayout(DATA_ID)) == E2E_OK
    assert (state.n_ok, state.n_skipped) == (2, 1)


def test_bad_crc_does_not_disturb_sequence() -> None:
    state = E2ERxState()
    assert e2e_check(state, _frame(6), E2eLayout(DATA_ID)) == E2E_OK
    corrupt = _frame(9)
    corrupt[0] ^= 0xFF
    assert e2e_check(state, corrupt, E2eLayout(DATA_ID)) == E2E_BAD_CRC
    assert state.last_counter == 6
    assert e2e_check(state, _frame(7), E2eLayout(DATA_ID)) == E2E_OK
    assert (state.n_ok, state.n_bad_crc) == (2, 1)


def test_short_frame_is_bad_crc() -> None:
    assert e2e_check(E2ERxState(), b"\x00", DATA_ID) == E2E_BAD_CRC


def test_counts_saturate_at_u16_max() -> None:
    state = E2ERxState()
    state.n_ok = state.n_bad_crc = state.n_repeated = state.n_skipped = 65534
    for _ in range(3):
        e2e_reset(state)
        assert e2e_check(state, _frame(0), E2eLayout(DATA_ID)) == E2E_OK
        assert e2e_check(state, _frame(0), E2eLayout(DATA_ID)) == E2E_REPEATED
        assert e2e_check(state, _frame(5), E2eLayout(DATA_ID)) == E2E_SKIPPED
        assert e2e_check(state, b"\x00\x00\x00", E2eLayout(DATA_ID)) == E2E_BAD_CRC
    assert (state.n_ok, state.n_bad_crc, state.n_repeated, state.n_skipped) == (65535,) * 4


def test_protect_refuses_out_of_range_counter() -> None:
    with pytest.raises(ValueError):
        protect(bytearray(4), 16, E2eLayout(DATA_ID))
