"""E2E protection of CAN frames: AUTOSAR E2E profile 5 (sender and receiver side).

This module runs inside the ECU's control tick, so it uses integers only (no float, no true
division, no imports beyond ``__future__`` and the width names; the purity scan and the
width-checked mode cover it).

Which profile and why
---------------------
Profile 5 (``E2E_P05``): a 16-bit CRC and an 8-bit alive counter in a 3-byte header, a 16-bit
data id folded into the CRC but not sent. The bench used profile 2's layout before (8-bit CRC,
4-bit counter); a reliability campaign showed what that costs:

* a 4-bit counter has 16 values, so any acceptance window is a large share of them (once a
  burst of bad-CRC frames had widened the accepted step, about 15 of 16 CRC-valid random
  frames were accepted), and a replayed frame is accepted whenever its counter happens to fit;
* an 8-bit CRC lets 1 in 256 random payloads through.

Profile 5 is the AUTOSAR profile with a 16-bit CRC and an 8-bit counter in the shortest
header: profiles 1, 2, 11 and 22 have 8-bit CRCs and 4-bit counters; 4 and 7 (32- and 64-bit
CRCs) have 12- and 20-byte headers that an 8-byte classic frame cannot carry; 6 adds a 16-bit
length our fixed-length frames do not need. Its header costs one byte more than profile 2's.

Layout (the only one implemented; ``canlayer.dbc`` refuses any other with one line): the CRC in
bytes 0-1, little-endian (low byte first, as ``cantools.autosar.end_to_end`` reads it), the
counter in byte 2 (0..255, wrapping), the signals after it. The DBC types the fields with the
signal attribute ``E2E_Role`` (``Crc`` at ``0|16``, ``Counter`` at ``16|8``) and gives each
protected message an ``E2E_DataId`` (16 bits); ``canlayer.dbc`` turns that into an
:class:`E2eLayout`.

CRC: CRC-16/CCITT-FALSE (polynomial 0x1021, init 0xFFFF, no reflection, final xor 0; check value
of ``b"123456789"`` is 0x29B1), computed over the frame's bytes after the two CRC bytes (counter
included) and then the data id, low byte first, then high byte. This is exactly
``cantools.autosar.end_to_end.compute_profile5_crc(payload, data_id)``; the tests compare both.
The table is built at import with the same shift-and-xor loop a target's start-up code would
use, so no magic constants are pasted in.

Receiver rules (``e2e_check``), AUTOSAR ``E2E_P05Check``-like, in the order they are applied:

1. CRC wrong (or a frame shorter than the header) -> ``E2E_BAD_CRC``, rejected. Nothing of the
   frame is trusted, its counter included, so ``last_counter`` stays; ``lost`` (the frames
   rejected for their CRC since the frame ``last_counter`` came from) counts it, saturating at
   ``LOST_CAP``.
2. First good frame after reset (``last_counter == -1``) -> ``E2E_OK``; the sequence starts there.
3. ``delta = (counter - last_counter) mod 256``:

   * ``delta == 0`` -> ``E2E_REPEATED``, rejected (a stuck sender or a replay of the last frame
     must not look fresh to the controller); ``last_counter`` and ``lost`` stay;
   * ``1 <= delta <= MAX_DELTA`` with ``MAX_DELTA = 1 + min(lost, LOST_CAP)`` -> ``E2E_OK``
     (``delta > 1``: frames were lost, and the bad-CRC frames just seen explain the gap; counted
     in ``n_ok_some_lost``, AUTOSAR's OKSOMELOST);
   * ``delta > MAX_DELTA`` -> ``E2E_WRONGSEQUENCE``, rejected, and ``last_counter`` follows the
     received counter, so the next in-sequence frame is accepted again (resynchronisation after
     one rejected frame instead of a permanent lock-out; AUTOSAR P05 also stores the counter).

   OK and WRONGSEQUENCE clear ``lost``.

What the window costs and buys (``LOST_CAP = 6``):

* a burst of up to ``LOST_CAP`` corrupted frames costs only its own frames (the first good frame
  after it is within ``1 + lost``); a longer burst costs one more frame (WRONGSEQUENCE, then
  resync). 6 is the longest burst the bench's fault tests (``crc-corrupt:6``) require to pass
  at the cost of its own frames, and the smallest cap that does;
* a CRC-valid frame that is not the expected one (a random frame that happens to pass the CRC,
  or a replay of an old frame) is accepted only if its counter falls in the window: with no
  preceding CRC errors only ``delta == 1`` is, probability 1/256 for a counter that is uniform
  over 0..255; right after ``n`` bad-CRC frames ``(1 + min(n, LOST_CAP))/256``, at most 7/256
  (2.7 %). A random payload must first pass the 16-bit CRC (1 in 65536), so a random frame is
  accepted with probability at most 7/2^24. (A replay of the frame sent exactly 255 frames, or
  a multiple of 256 frames minus one, earlier has the expected counter: no 8-bit counter can
  tell it apart; profile 5 has no freshness value.)

A receiver that sees rejections keep coming must not go on trusting the stream at 1 in 2:
``canlayer.com`` adds a per-message error bucket on top of these rules (the AUTOSAR E2E state
machine's role) that marks a message *invalid* under a sustained rejection rate. Each outcome is
counted here in a saturating unsigned 16-bit counter. After a receive timeout the caller calls
``e2e_reset``.
"""
# fxp: tick

from __future__ import annotations

from canlayer.intwidth import I16, U8, U16

E2E_OK = 0
E2E_BAD_CRC = 1
E2E_REPEATED = 2
E2E_WRONGSEQUENCE = 3

CRC16_POLY = 0x1021
CRC16_INIT = 0xFFFF
CRC16_XOR_OUT = 0x0000
CRC_BYTES = 2  # bytes 0-1, little-endian
COUNTER_BYTE = 2
HEADER_BYTES = 3
COUNTER_MASK = 0xFF  # 8-bit alive counter
DATA_ID_MAX = 0xFFFF  # AUTOSAR P05 data ids are 16 bits
LOST_CAP = 6  # bad-CRC frames that may widen the accepted counter step (see module docstring)
U16_MAX = 0xFFFF


class E2eLayout:
    """One message's E2E configuration: its ``data_id`` (the header is the profile-5 one).

    Built offline by ``canlayer.dbc`` from the DBC's typed fields.
    """

    __slots__ = ("data_id",)

    data_id: U16

    def __init__(self, data_id: int) -> None:
        if not 0 <= data_id <= DATA_ID_MAX:
            raise ValueError(f"E2E data id {data_id} does not fit 16 bits")
        self.data_id = data_id

    def __repr__(self) -> str:
        return f"E2eLayout(profile 5, data_id={self.data_id:#06x})"


def _build_crc16_table(poly: int) -> tuple[int, ...]:
    """256-entry MSB-first CRC16 table: entry ``i`` is ``i << 8`` pushed through 8 shift/xor
    steps."""
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            if crc & 0x8000:
                crc = ((crc << 1) ^ poly) & 0xFFFF
            else:
                crc = (crc << 1) & 0xFFFF
        table.append(crc)
    return tuple(table)


CRC16_TABLE: tuple[int, ...] = _build_crc16_table(CRC16_POLY)


def crc16_ccitt_false(data: bytes | bytearray, crc: U16 = CRC16_INIT) -> U16:
    """CRC-16/CCITT-FALSE of ``data`` (check value of ``b"123456789"`` is 0x29B1)."""
    table = CRC16_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc ^ CRC16_XOR_OUT


def crc16_profile5(payload: bytes | bytearray, data_id: U16) -> U16:
    """Profile-5 CRC of a frame: over bytes 2.. (the CRC bytes excluded), then the data id, low
    byte first."""
    table = CRC16_TABLE
    crc: U16 = CRC16_INIT
    for i in range(CRC_BYTES, len(payload)):
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ payload[i]]
    crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ (data_id & 0xFF)]
    crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ (data_id >> 8)]
    return crc ^ CRC16_XOR_OUT


def protect(payload: bytearray, counter: int, layout: E2eLayout) -> None:
    """Write ``counter`` into byte 2, then the CRC into bytes 0-1 (low byte first).

    The counter must be in range: a sender with a wrapping bug should fail loudly here.
    """
    if counter < 0 or counter > COUNTER_MASK:
        raise ValueError("E2E counter out of range")
    if len(payload) < HEADER_BYTES:
        raise ValueError("frame shorter than the E2E profile 5 header")
    payload[COUNTER_BYTE] = counter
    crc = crc16_profile5(payload, layout.data_id)
    payload[0] = crc & 0xFF
    payload[1] = crc >> 8


class E2ERxState:
    """Receiver state of one protected frame: last accepted counter and outcome counts.

    ``last_counter`` is -1 until the first good frame; ``lost`` counts the frames rejected for a
    bad CRC since the frame ``last_counter`` came from (saturating at ``LOST_CAP``). The counts
    saturate at 65535 (u16 on the target, as reported in the diagnostic frames).
    """

    __slots__ = ("last_counter", "lost", "n_ok", "n_ok_some_lost", "n_bad_crc", "n_repeated",
                 "n_wrong_sequence")

    last_counter: I16
    lost: U8
    n_ok: U16
    n_ok_some_lost: U16
    n_bad_crc: U16
    n_repeated: U16
    n_wrong_sequence: U16

    def __init__(self) -> None:
        self.last_counter = -1
        self.lost = 0
        self.n_ok = 0
        self.n_ok_some_lost = 0  # accepted with delta > 1 (included in n_ok)
        self.n_bad_crc = 0
        self.n_repeated = 0
        self.n_wrong_sequence = 0

    def rejected(self) -> int:
        """Frames rejected so far (each count saturates separately)."""
        return self.n_bad_crc + self.n_repeated + self.n_wrong_sequence

    def __repr__(self) -> str:
        return (
            f"E2ERxState(last_counter={self.last_counter}, lost={self.lost}, n_ok={self.n_ok}, "
            f"n_bad_crc={self.n_bad_crc}, n_repeated={self.n_repeated}, "
            f"n_wrong_sequence={self.n_wrong_sequence})"
        )


def _inc_u16(n: U16) -> U16:
    """Saturating u16 increment."""
    if n < U16_MAX:
        return n + 1
    return U16_MAX


def e2e_reset(state: E2ERxState) -> None:
    """Forget the sequence (after a receive timeout); the counts are kept, they are diagnostics."""
    state.last_counter = -1
    state.lost = 0


def e2e_check(state: E2ERxState, payload: bytes | bytearray, layout: E2eLayout) -> int:
    """Check one received frame against ``state`` and update it; returns an ``E2E_*`` constant.

    Only ``E2E_OK`` means the content may be used. See the module docstring for the rules.
    """
    if (len(payload) < HEADER_BYTES
            or payload[0] | (payload[1] << 8) != crc16_profile5(payload, layout.data_id)):
        state.n_bad_crc = _inc_u16(state.n_bad_crc)
        if state.lost < LOST_CAP:
            state.lost += 1
        return E2E_BAD_CRC
    counter: U8 = payload[COUNTER_BYTE]
    last = state.last_counter
    if last < 0:
        state.last_counter = counter
        state.lost = 0
        state.n_ok = _inc_u16(state.n_ok)
        return E2E_OK
    delta: U8 = (counter - last) & COUNTER_MASK
    if delta == 0:
        state.n_repeated = _inc_u16(state.n_repeated)
        return E2E_REPEATED
    # The frames already rejected for their CRC explain a gap of up to ``lost`` counts: the
    # first good frame after them is in sequence, not a wrong sequence (it would otherwise be a
    # second, spurious rejection of a perfectly good frame).
    max_delta: U8 = 1 + state.lost
    state.last_counter = counter
    state.lost = 0
    if delta <= max_delta:
        state.n_ok = _inc_u16(state.n_ok)
        if delta > 1:
            state.n_ok_some_lost = _inc_u16(state.n_ok_some_lost)
        return E2E_OK
    state.n_wrong_sequence = _inc_u16(state.n_wrong_sequence)
    return E2E_WRONGSEQUENCE
