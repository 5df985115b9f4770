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
use, so no magic constants are pasted in. ``crc16_profile5`` (every frame, both ways) takes two
bytes per step through a 65536-entry table derived from it (``CRC16_TABLE2``: 128 KiB as u16 on
a target, ~2 MiB as a Python tuple; half the steps of the byte-wise loop, bit for bit the same
CRC); ``crc16_ccitt_false`` stays byte-wise.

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
   * ``delta > MAX_DELTA`` -> ``E2E_WRONGSEQUENCE``, rejected. The sequence does *not* move to
     the received counter at once: it becomes the ``candidate``, and the receiver moves to it
     only when the next CRC-valid frame continues it by exactly one (two consecutive frames
     agree on a new sequence: a *resynchronisation*, counted in ``n_resync``). A frame in
     sequence with ``last_counter`` drops the candidate. ``lost`` stays (the bad-CRC frames
     still explain a gap of the old sequence).

     Why not AUTOSAR P05's "store the received counter": on a bus with a third member, one
     injected or replayed CRC-valid frame then moved the sequence, so the genuine frame after it
     was rejected too (a lockstep plant waited for an actuation that never came). Now a lone
     foreign frame costs only itself, and a sender that really jumped (a gap without CRC errors,
     a corrupted burst longer than ``LOST_CAP``, a restart) still costs exactly one frame: the
     jumped-to frame is rejected, the one after it resynchronises.

   OK clears ``lost`` and the candidate.

A ``REPEATED`` frame whose CRC differs from the last accepted frame's is also a *conflict*
(``n_conflict``): two different frames under one counter. Either the sender's counter is stuck
while its data moves on, or a second sender used the counter (a replay or a forgery that was
accepted first, whose genuine twin arrives now). The receiver cannot tell which and rejects it
as REPEATED; the count (and ``conflict_crc``) lets the bench, which knows what it sent, tell.

What the window costs and buys (``LOST_CAP = 6``):

* a burst of up to ``LOST_CAP`` corrupted frames costs only its own frames (the first good frame
  after it is within ``1 + lost``); a longer burst costs one more frame (WRONGSEQUENCE, then
  resync). 6 is the longest burst the bench's fault tests (``crc-corrupt:6``) require to pass
  at the cost of its own frames, and the smallest cap that does;
* a CRC-valid frame that is not the expected one (a random frame that happens to pass the CRC,
  or a replay of an old frame) is accepted only if its counter falls in the window: with no
  preceding CRC errors only ``delta == 1`` is, probability 1/256 for a counter that is uniform
  over 0..255; right after ``n`` bad-CRC frames ``(1 + min(n, LOST_CAP))/256``, at most 7/256
  (2.7 %). Two foreign frames in a row with consecutive counters (a replayed pair) can also
  make the receiver resynchronise onto them (1/256 for two independent replays); that is
  counted in ``n_resync``, which a sender without gaps never causes. A random payload must
  first pass the 16-bit CRC (1 in 65536), so a random frame is accepted with probability at
  most 7/2^24. (A replay of the frame sent exactly 255 frames, or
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


def _build_crc16_table2(table: tuple[int, ...]) -> tuple[int, ...]:
    """Two bytes per step: entry ``w`` is the CRC register after the bytes ``w >> 8`` and
    ``w & 0xFF`` went through two byte-wise steps from a register of 0. A step from register
    ``crc`` over bytes ``b0, b1`` is then ``table2[crc ^ (b0 << 8 | b1)]`` (a 16-bit register
    is shifted out whole by 16 bits, so only the xor of it and the two bytes matters)."""
    out = []
    for w in range(1 << 16):
        t = table[w >> 8]
        out.append(((t << 8) & 0xFFFF) ^ table[(w & 0xFF) ^ (t >> 8)])
    return tuple(out)


CRC16_TABLE2: tuple[int, ...] = _build_crc16_table2(CRC16_TABLE)


def crc16_profile5(payload: bytes | bytearray, data_id: U16) -> U16:
    """Profile-5 CRC of a frame: over bytes 2.. (the CRC bytes excluded), then the data id, low
    byte first; two bytes per step (``CRC16_TABLE2``), an odd last payload byte alone."""
    table2 = CRC16_TABLE2
    crc: U16 = CRC16_INIT
    n: int = len(payload)
    i: int = CRC_BYTES
    while i + 1 < n:
        crc = table2[crc ^ ((payload[i] << 8) | payload[i + 1])]
        i += 2
    if i < n:
        crc = ((crc << 8) & 0xFFFF) ^ CRC16_TABLE[(crc >> 8) ^ payload[i]]
    crc = table2[crc ^ (((data_id & 0xFF) << 8) | (data_id >> 8))]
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

    ``last_counter`` is -1 until the first good frame; ``last_crc`` is the CRC field of that
    frame; ``lost`` counts the frames rejected for a bad CRC since the frame ``last_counter``
    came from (saturating at ``LOST_CAP``); ``candidate`` is the counter of the last
    WRONGSEQUENCE frame, the sequence the receiver moves to if the next frame continues it (-1:
    none). The counts saturate at 65535 (u16 on the target, as reported in the diagnostic
    frames); ``n_conflict`` is a subset of ``n_repeated``, ``n_resync`` of ``n_ok``;
    ``conflict_crc`` is the CRC field of the last conflicting frame.
    """

    __slots__ = ("last_counter", "last_crc", "lost", "candidate", "n_ok", "n_ok_some_lost",
                 "n_bad_crc", "n_repeated", "n_wrong_sequence", "n_conflict", "n_resync",
                 "conflict_crc")

    last_counter: I16
    last_crc: U16
    lost: U8
    candidate: I16
    n_ok: U16
    n_ok_some_lost: U16
    n_bad_crc: U16
    n_repeated: U16
    n_wrong_sequence: U16
    n_conflict: U16
    n_resync: U16
    conflict_crc: U16

    def __init__(self) -> None:
        self.last_counter = -1
        self.last_crc = 0
        self.lost = 0
        self.candidate = -1
        self.n_ok = 0
        self.n_ok_some_lost = 0  # accepted with delta > 1 (included in n_ok)
        self.n_bad_crc = 0
        self.n_repeated = 0
        self.n_wrong_sequence = 0
        self.n_conflict = 0  # repeated counter, other CRC (included in n_repeated)
        self.n_resync = 0  # accepted by moving to a new sequence (included in n_ok)
        self.conflict_crc = 0

    def rejected(self) -> int:
        """Frames rejected so far (each count saturates separately)."""
        return self.n_bad_crc + self.n_repeated + self.n_wrong_sequence

    def __repr__(self) -> str:
        return (
            f"E2ERxState(last_counter={self.last_counter}, lost={self.lost}, "
            f"candidate={self.candidate}, n_ok={self.n_ok}, n_bad_crc={self.n_bad_crc}, "
            f"n_repeated={self.n_repeated}, n_wrong_sequence={self.n_wrong_sequence}, "
            f"n_conflict={self.n_conflict}, n_resync={self.n_resync})"
        )


def inc_u16(n: U16) -> U16:
    """Saturating u16 increment."""
    if n < U16_MAX:
        return n + 1
    return U16_MAX


def e2e_reset(state: E2ERxState) -> None:
    """Forget the sequence (after a receive timeout); the counts are kept, they are diagnostics."""
    state.last_counter = -1
    state.lost = 0
    state.candidate = -1


def _accept(state: E2ERxState, counter: U8, crc: U16) -> None:
    """``counter`` is the sequence now: the frame with CRC field ``crc`` is accepted."""
    state.last_counter = counter
    state.last_crc = crc
    state.lost = 0
    state.candidate = -1
    state.n_ok = inc_u16(state.n_ok)


def e2e_lost(state: E2ERxState) -> None:
    """A frame of this message was refused below E2E (SecOC: its MAC): counted like a bad CRC
    in ``lost``, so that the gap it leaves in the counter sequence is explained (rule 1)."""
    if state.lost < LOST_CAP:
        state.lost += 1


def e2e_check(state: E2ERxState, payload: bytes | bytearray, layout: E2eLayout) -> int:
    """Check one received frame against ``state`` and update it; returns an ``E2E_*`` constant.

    Only ``E2E_OK`` means the content may be used. See the module docstring for the rules.
    """
    if len(payload) < HEADER_BYTES:
        crc: U16 = 0
        crc_ok = False
    else:
        crc = payload[0] | (payload[1] << 8)
        crc_ok = crc == crc16_profile5(payload, layout.data_id)
    if not crc_ok:
        state.n_bad_crc = inc_u16(state.n_bad_crc)
        e2e_lost(state)
        return E2E_BAD_CRC
    counter: U8 = payload[COUNTER_BYTE]
    last = state.last_counter
    if last < 0:
        _accept(state, counter, crc)
        return E2E_OK
    delta: U8 = (counter - last) & COUNTER_MASK
    if delta == 0:
        state.n_repeated = inc_u16(state.n_repeated)
        if crc != state.last_crc:  # the same counter, other content: a stuck counter or a forgery
            state.n_conflict = inc_u16(state.n_conflict)
            state.conflict_crc = crc
        return E2E_REPEATED
    # The frames already rejected for their CRC explain a gap of up to ``lost`` counts: the
    # first good frame after them is in sequence, not a wrong sequence (it would otherwise be a
    # second, spurious rejection of a perfectly good frame).
    max_delta: U8 = 1 + state.lost
    if delta <= max_delta:
        if delta > 1:
            state.n_ok_some_lost = inc_u16(state.n_ok_some_lost)
        _accept(state, counter, crc)
        return E2E_OK
    cand = state.candidate
    if cand >= 0 and ((counter - cand) & COUNTER_MASK) == 1:
        # Two consecutive frames continue a new sequence: the sender jumped, follow it.
        state.n_resync = inc_u16(state.n_resync)
        _accept(state, counter, crc)
        return E2E_OK
    state.candidate = counter  # remembered, not followed: a lone foreign frame costs only itself
    state.n_wrong_sequence = inc_u16(state.n_wrong_sequence)
    return E2E_WRONGSEQUENCE
