"""E2E protection of CAN frames: CRC, alive counter and data id (sender and receiver side).

This module runs inside the ECU's control tick, so it uses integers only (no float, no true
division, no imports beyond ``__future__`` and the width names; the purity scan and the
width-checked mode cover it).

Where the fields are is not found by bit position: the DBC types them with the signal attribute
``E2E_Role`` (``Crc``, ``Counter``) and gives each protected message an ``E2E_DataId``;
``canlayer.dbc`` turns that into an :class:`E2eLayout` and refuses layouts this module does not
implement. Implemented: an 8-bit CRC in byte 0 and a 4-bit counter in the low nibble of byte 1
(the AUTOSAR profile-2 layout; the high nibble carries ordinary signals).

CRC: CRC-8/AUTOSAR (SAE-J1850 variant with polynomial 0x2F, init 0xFF, final xor 0xFF), computed
over ``payload[1:] + bytes([data_id])``. This is the byte order of
``cantools.autosar.end_to_end.compute_profile2_crc(payload, data_id)`` (single data id, i.e. the
id does not depend on the counter as in full profile 2's DataIDList); the tests compare both.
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
   exactly its own frames), rejected, but ``last_counter`` follows the received counter so the
   next in-sequence frame is accepted again (resynchronisation after one rejected frame instead
   of a permanent lock-out).
5. Otherwise ``E2E_OK``.

These correspond to AUTOSAR E2E profile 2's ``E2E_P02Check`` with ``MaxDeltaCounter = 1``
(status REPEATED for delta 0, WRONGSEQUENCE for delta > 1, both rejected, with resync on the
next good frame) and to the checksum/counter checks of opendbc/panda's safety layer, which also
reject a frame with a bad checksum or unexpected counter. Each outcome is counted in a saturating
unsigned 16-bit counter. After a receive timeout the caller calls ``e2e_reset``.
"""
# fxp: tick

from __future__ import annotations

from canlayer.intwidth import I16, U8, U16

E2E_OK = 0
E2E_BAD_CRC = 1
E2E_REPEATED = 2
E2E_SKIPPED = 3

CRC8_POLY = 0x2F
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
COUNTER_MASK = 0x0F
U16_MAX = 0xFFFF


class E2eLayout:
    """Where one message's E2E fields are: ``data_id``, CRC width and position, counter mask.

    Built offline by ``canlayer.dbc`` from the DBC's typed fields; only the layout documented in
    the module docstring exists (``crc_bits == 8`` at byte 0, counter in byte 1's low nibble).
    """

    __slots__ = ("data_id", "crc_bits", "counter_byte", "counter_mask")

    data_id: U16
    crc_bits: U8
    counter_byte: U8
    counter_mask: U8

    def __init__(self, data_id: int, crc_bits: int = 8, counter_byte: int = 1,
                 counter_mask: int = COUNTER_MASK) -> None:
        self.data_id = data_id
        self.crc_bits = crc_bits
        self.counter_byte = counter_byte
        self.counter_mask = counter_mask

    def __repr__(self) -> str:
        return (f"E2eLayout(data_id={self.data_id}, crc_bits={self.crc_bits}, "
                f"counter_byte={self.counter_byte}, counter_mask={self.counter_mask:#x})")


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


def protect(payload: bytearray, counter: int, layout: E2eLayout) -> None:
    """Write ``counter`` into the counter field, then the CRC into byte 0.

    The other bits of the counter's byte carry ordinary signals (``HBridgeEnable``,
    ``EcuState``) and are kept. The counter must be in range: a sender with a wrapping bug should
    fail loudly here.
    """
    mask = layout.counter_mask
    if counter < 0 or counter > mask:
        raise ValueError("E2E counter out of range")
    i = layout.counter_byte
    payload[i] = (payload[i] & (0xFF ^ mask)) | counter
    payload[0] = crc8_profile2(payload, layout.data_id)


class E2ERxState:
    """Receiver state of one protected frame: last accepted counter and outcome counts.

    ``last_counter`` is -1 until the first good frame. The counts saturate at 65535 (u16 on the
    target, as reported in the diagnostic frames).
    """

    __slots__ = ("last_counter", "lost", "n_ok", "n_bad_crc", "n_repeated", "n_skipped")

    last_counter: I16
    lost: U8
    n_ok: U16
    n_bad_crc: U16
    n_repeated: U16
    n_skipped: U16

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


def e2e_check(state: E2ERxState, payload: bytes | bytearray, layout: E2eLayout) -> int:
    """Check one received frame against ``state`` and update it; returns an ``E2E_*`` constant.

    Only ``E2E_OK`` means the content may be used. See the module docstring for the rules.
    """
    if len(payload) < 2 or payload[0] != crc8_profile2(payload, layout.data_id):
        state.n_bad_crc = _inc_u16(state.n_bad_crc)
        if state.lost < COUNTER_MASK - 1:
            state.lost += 1
        return E2E_BAD_CRC
    mask = layout.counter_mask
    counter = payload[layout.counter_byte] & mask
    last = state.last_counter
    lost = state.lost
    state.lost = 0
    delta = (counter - last) & mask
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
