"""AUTOSAR E2E profile-2 style protection of CAN frames (sender and receiver side).

This module runs inside the ECU's control tick, so it uses integers only: no float, no
division, no imports beyond ``__future__`` (``tests/test_e2e.py`` scans the AST to keep it so).

Frame layout (``dbc/etb.dbc``): byte 0 is the CRC8, the low nibble of byte 1 is a 4-bit alive
counter; every frame has its own data id (DBC attribute ``E2E_DataId``).

CRC: CRC-8/AUTOSAR (SAE-J1850 variant with polynomial 0x2F, init 0xFF, final xor 0xFF), computed
over ``payload[1:] + bytes([data_id])``. This is the byte order of
``cantools.autosar.end_to_end.compute_profile2_crc(payload, data_id)`` (single data id, i.e. the
id does not depend on the counter as in full profile 2's DataIDList); the test compares both.
The table is built at import with the same shift-and-xor loop a target's start-up code would
use, so no magic constants are pasted in.

Receiver rules (``e2e_check``), in the order they are applied:

1. CRC wrong -> ``E2E_BAD_CRC``, frame rejected. ``last_counter`` is *not* updated: the content,
   counter included, is untrusted.
2. First good frame after reset (``last_counter == -1``) -> ``E2E_OK``; the sequence starts there.
3. Counter equal to the last one -> ``E2E_REPEATED``, rejected (a stuck sender or a replayed frame
   must not look fresh to the controller).
4. Counter not ``(last + 1) mod 16`` -> ``E2E_SKIPPED`` (frames already rejected for a bad CRC
   since the last good one widen the accepted step by their number, so a corrupted burst costs
   exactly its own frames), rejected, but ``last_counter`` follows the
   received counter so the next in-sequence frame is accepted again (resynchronisation after one
   rejected frame instead of a permanent lock-out).
5. Otherwise ``E2E_OK``.

These correspond to AUTOSAR E2E profile 2's ``E2E_P02Check`` with ``MaxDeltaCounter = 1``
(status REPEATED for delta 0, WRONGSEQUENCE for delta > 1, both rejected, with resync on the
next good frame) and to the checksum/counter checks of opendbc/panda's safety layer, which also
reject a frame with a bad checksum or unexpected counter (panda tolerates a few wrong counters,
``MAX_WRONG_COUNTERS``, before it declares the message invalid; here the tolerance is left to the
caller's timeout logic). Each outcome is counted in a saturating unsigned 16-bit counter, the
values that ``ETB_DIAG`` reports. After a receive timeout the caller calls ``e2e_reset``.
"""

from __future__ import annotations

E2E_OK = 0
E2E_BAD_CRC = 1
E2E_REPEATED = 2
E2E_SKIPPED = 3

CRC8_POLY = 0x2F
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
COUNTER_MASK = 0x0F
U16_MAX = 0xFFFF


def _build_crc8_table(poly: int) -> tuple[int, ...]:
    """256-entry MSB-first CRC8 table: entry ``i`` is ``i`` pushed through 8 shift/xor steps."""
    table = []
    for i in range(256):
        crc = i
        for _ in range(8):
            if crc & 0x80:
                crc = ((crc << 1) ^ poly) & 0xFF
            else:
                crc = (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE: tuple[int, ...] = _build_crc8_table(CRC8_POLY)


def crc8_autosar(data: bytes | bytearray, crc: int = CRC8_INIT) -> int:
    """CRC-8/AUTOSAR of ``data`` (check value of ``b"123456789"`` is 0xDF)."""
    table = CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOR_OUT


def crc8_profile2(payload: bytes | bytearray, data_id: int) -> int:
    """Profile-2 CRC of a frame: CRC over bytes 1.. and then the data id (byte 0 is excluded)."""
    table = CRC8_TABLE
    crc = CRC8_INIT
    for i in range(1, len(payload)):
        crc = table[crc ^ payload[i]]
    crc = table[crc ^ (data_id & 0xFF)]
    return crc ^ CRC8_XOR_OUT


def protect(payload: bytearray, counter: int, data_id: int) -> None:
    """Write ``counter`` (0..15) into the low nibble of byte 1, then the CRC into byte 0.

    The high nibble of byte 1 carries ordinary signals (``HBridgeEnable``, ``EcuState``) and is
    kept. The counter must be in range: a sender with a wrapping bug should fail loudly here.
    """
    if counter < 0 or counter > COUNTER_MASK:
        raise ValueError("E2E counter out of range 0..15")
    payload[1] = (payload[1] & 0xF0) | counter
    payload[0] = crc8_profile2(payload, data_id)


class E2ERxState:
    """Receiver state of one protected frame: last accepted counter and outcome counts.

    ``last_counter`` is -1 until the first good frame. The counts saturate at 65535 (u16 on the
    target, as reported in ``ETB_DIAG``).
    """

    __slots__ = ("last_counter", "lost", "n_ok", "n_bad_crc", "n_repeated", "n_skipped")

    def __init__(self) -> None:
        self.last_counter = -1
        self.lost = 0  # frames rejected for a bad CRC since the last good one
        self.n_ok = 0
        self.n_bad_crc = 0
        self.n_repeated = 0
        self.n_skipped = 0

    def __repr__(self) -> str:
        return (
            f"E2ERxState(last_counter={self.last_counter}, n_ok={self.n_ok}, "
            f"n_bad_crc={self.n_bad_crc}, n_repeated={self.n_repeated}, "
            f"n_skipped={self.n_skipped})"
        )


def _inc_u16(n: int) -> int:
    """Saturating u16 increment."""
    if n < U16_MAX:
        return n + 1
    return U16_MAX


def e2e_reset(state: E2ERxState) -> None:
    """Forget the sequence (after a receive timeout); the counts are kept, they are diagnostics."""
    state.last_counter = -1


def e2e_check(state: E2ERxState, payload: bytes | bytearray, data_id: int) -> int:
    """Check one received frame against ``state`` and update it; returns an ``E2E_*`` constant.

    Only ``E2E_OK`` means the content may be used. See the module docstring for the rules.
    """
    if len(payload) < 2 or payload[0] != crc8_profile2(payload, data_id):
        state.n_bad_crc = _inc_u16(state.n_bad_crc)
        if state.lost < COUNTER_MASK - 1:
            state.lost += 1
        return E2E_BAD_CRC
    counter = payload[1] & COUNTER_MASK
    last = state.last_counter
    lost = state.lost
    state.lost = 0
    delta = (counter - last) & COUNTER_MASK
    # The frames already rejected for their CRC explain a gap of up to ``lost`` counts: the
    # first good frame after them is in sequence, not skipped (it would otherwise be a second,
    # spurious rejection of a perfectly good frame).
    if last < 0 or 1 <= delta <= 1 + lost:
        state.last_counter = counter
        state.n_ok = _inc_u16(state.n_ok)
        return E2E_OK
    if counter == last:
        state.n_repeated = _inc_u16(state.n_repeated)
        return E2E_REPEATED
    state.last_counter = counter
    state.n_skipped = _inc_u16(state.n_skipped)
    return E2E_SKIPPED
