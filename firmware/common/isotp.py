"""ISO-TP (ISO 15765-2) transport, server side: the ECU's end of a diagnostic channel.

UDS requests and responses (ISO 14229, ``firmware/common/uds.py``) are longer than a CAN frame;
ISO-TP cuts them into a first frame (FF) and consecutive frames (CF) paced by the receiver's
flow control (FC), or sends them whole in a single frame (SF). This is the ECU's side of it:
classic CAN, normal addressing (the whole 8 bytes are the N_PDU), one physical request id, an
optional functional (broadcast) request id, one response id. Every frame it sends has DLC 8,
padded with 0xCC.

It runs in the firmware: ``on_frame`` is the CAN receive interrupt (it only queues the frame),
``tick`` the 1 ms task (it handles the queued frames in arrival order, counts the timers down
in ticks and returns the frames to send), so the same frames at the same ticks always give the
same output. No input frame makes it raise: a frame it cannot use is ignored and counted.

Reception keeps at most one complete request for ``take_request``; a newer complete request
replaces one not yet taken (the tester that sent it no longer waits for the older one's
answer; counted in ``requests_dropped``). Reception and transmission are independent (ISO
15765-2 allows full duplex): a request can arrive while a response is still being sent.
"""
# fxp: tick

from __future__ import annotations

from canlayer.intwidth import I32, U8, U16, U32, U32_MAX
from canlayer.timebase import TICK_US

FRAME_BYTES = 8  # classic CAN; ISO 15765-2 TX_DL = 8
PAD_BYTE = 0xCC  # ISO 15765-2 frame padding: unused bytes of a frame are filled
SF_MAX_BYTES = FRAME_BYTES - 1  # SF_DL 1..7 behind the 1-byte SF N_PCI
FF_DATA_BYTES = FRAME_BYTES - 2  # behind the 2-byte FF N_PCI
CF_DATA_BYTES = FRAME_BYTES - 1  # behind the 1-byte CF N_PCI
FC_BYTES = 3  # FC N_PCI: FlowStatus, BlockSize, STmin
FF_DL_MIN = SF_MAX_BYTES + 1  # ISO 15765-2 9.6.3: shorter is an SF; such an FF is ignored
MESSAGE_MAX_BYTES = 0xFFF  # the largest 12-bit FF_DL; longer needs the escape, not supported

# N_PCI types: the high nibble of byte 0 (ISO 15765-2 9.6.1); 4..15 are reserved
PCI_SF = 0x0
PCI_FF = 0x1
PCI_CF = 0x2
PCI_FC = 0x3
# FC FlowStatus, the low nibble of the FC's byte 0 (ISO 15765-2 9.6.5.2); 3..15 are reserved
FS_CTS = 0x0
FS_WAIT = 0x1
FS_OVFL = 0x2

# ISO 15765-2 9.8.2, timeout values: N_Bs (sender waits for an FC) and N_Cr (receiver waits for
# a CF) are both 1000 ms
N_BS_TICKS = 1000 * 1000 // TICK_US
N_CR_TICKS = 1000 * 1000 // TICK_US
N_WFT_MAX = 10  # ISO 15765-2 9.7: FC.WAITs in a row a sender accepts (N_WFTmax, set by the system)
# FC STmin (ISO 15765-2 9.6.5.4): 0x00-0x7F ms, 0xF1-0xF9 100-900 us, the rest reserved (read
# as 0x7F)
STMIN_MAX_MS = 0x7F
STMIN_US_FIRST = 0xF1
STMIN_US_LAST = 0xF9
STMIN_US_STEP = 100
# With STmin 0 a tick sends at most this many CFs: an 8-byte frame takes up to 135 bits, 135 us
# at the bench's 1 Mbit/s, so 4 are about half of the bus in that millisecond; the cyclic
# frames have lower ids and win the arbitration.
MAX_CF_PER_TICK = 4
RX_FIFO_FRAMES = 64  # frames the receive interrupt can queue for one tick
SN_MASK = 0xF  # the CF sequence number counts 1, 2, .. 15, 0, 1 .. (ISO 15765-2 9.6.4)
COUNT_MAX = U32_MAX >> 1  # counters saturate at the I32 maximum

TX_IDLE = 0
TX_START = 1  # a response is queued: its SF or FF goes out in the next tick
TX_WAIT_FC = 2
TX_CF = 3

PADDING = bytes((PAD_BYTE,)) * FRAME_BYTES


def stmin_ticks(stmin: U8) -> U8:
    """Ticks from one CF to the next for an FC's STmin byte (ISO 15765-2 9.6.5.4; a reserved
    value counts as the longest, 0x7F ms). A time is rounded up to whole ticks, so 100-900 us
    is one tick: the CFs of one tick leave back to back (135 us apart at 1 Mbit/s), which would
    break such an STmin; only 0 allows several CFs in a tick."""
    if stmin <= STMIN_MAX_MS:
        return _ticks_from_us(stmin * 1000)
    if STMIN_US_FIRST <= stmin <= STMIN_US_LAST:
        return _ticks_from_us((stmin - STMIN_US_FIRST + 1) * STMIN_US_STEP)
    return _ticks_from_us(STMIN_MAX_MS * 1000)


def _ticks_from_us(us: I32) -> U8:
    return (us + TICK_US - 1) // TICK_US


def _inc(count: I32) -> I32:
    """``count + 1``, saturating: a counter never wraps."""
    return count + 1 if count < COUNT_MAX else count


def _frame(pci: bytes, data: bytes) -> bytes:
    """An 8-byte frame: the N_PCI bytes, the data, padding."""
    return (pci + data + PADDING)[:FRAME_BYTES]


def _fc(flow_status: U8, block_size: U8, stmin: U8) -> bytes:
    return _frame(bytes((PCI_FC << 4 | flow_status, block_size, stmin)), b"")


class IsoTpServer:
    """One ISO-TP channel of the ECU (see the module docstring).

    ``phys_rx_id``: the tester's physical request id (it also carries the tester's FCs);
    ``tx_id``: the ECU's response id (its FCs too); ``func_rx_id``: the functional request id
    (SF only) or None; ``rx_buffer_bytes`` (8..4095): the longest request accepted, longer ones
    get FC OVFL; ``block_size`` (0..255, 0: one FC for the whole message) and ``stmin_ms``
    (0..127) go into the FCs this server sends. A bad parameter raises ValueError when built,
    never in the tick.

    Counters: ``frames_ignored`` (frames on this channel that had no effect: too short for
    their N_PCI, unknown type, SF_DL 0, FF_DL < 8, a CF or FC not expected, FF/CF/FC on the
    functional id), ``fifo_overflows`` (frames lost because the receive queue was full),
    ``rx_aborted`` (receptions given up: wrong SN, a new SF/FF, N_Cr; ``rx_timeouts`` counts
    the N_Cr ones again), ``rx_overflows`` (FFs answered with FC OVFL), ``requests_dropped``
    (a complete request replaced before it was taken), ``tx_aborted`` (transmissions given up:
    FC OVFL, an invalid FlowStatus, more than N_WFT_MAX FC.WAITs, N_Bs; ``tx_timeouts`` counts
    the N_Bs ones again).
    """

    phys_rx_id: U32
    tx_id: U32
    func_rx_id: U32 | None
    rx_buffer_bytes: U16
    block_size: U8
    stmin_ms: U8
    # reception
    _rx_active: bool
    _rx_len_bytes: U16
    _rx_pos_bytes: U16
    _rx_sn: U8  # the SN the next CF must have
    _rx_block_left: U8  # CFs until the next FC (block_size > 0)
    _rx_cr_ticks: U16  # N_Cr left
    # transmission
    _tx_state: U8
    _tx_len_bytes: U16
    _tx_pos_bytes: U16
    _tx_sn: U8
    _tx_block_size: U8  # the tester's BS: CFs per block, 0 = no further FC
    _tx_block_left: U8
    _tx_stmin_ticks: U8
    _tx_gap_ticks: U8  # ticks until the next CF may go
    _tx_bs_ticks: U16  # N_Bs left
    _tx_waits: U8  # FC.WAITs in a row
    # counters (see the class docstring)
    frames_ignored: I32
    fifo_overflows: I32
    rx_aborted: I32
    rx_timeouts: I32
    rx_overflows: I32
    requests_dropped: I32
    tx_aborted: I32
    tx_timeouts: I32

    def __init__(self, phys_rx_id: int, tx_id: int, func_rx_id: int | None,
                 rx_buffer_bytes: int, block_size: int = 0, stmin_ms: int = 0) -> None:
        if not FF_DL_MIN <= rx_buffer_bytes <= MESSAGE_MAX_BYTES:
            raise ValueError(f"rx_buffer_bytes {rx_buffer_bytes} is not in 8..4095")
        if not 0 <= block_size <= 0xFF or not 0 <= stmin_ms <= STMIN_MAX_MS:
            raise ValueError(f"block_size {block_size} (0..255) or stmin_ms {stmin_ms} (0..127)")
        if func_rx_id in (phys_rx_id, tx_id) or phys_rx_id == tx_id:
            raise ValueError("the request, functional and response ids must differ")
        self.phys_rx_id = phys_rx_id
        self.tx_id = tx_id
        self.func_rx_id = func_rx_id
        self.rx_buffer_bytes = rx_buffer_bytes
        self.block_size = block_size
        self.stmin_ms = stmin_ms
        self._rx_fifo: list[tuple[bool, bytes]] = []
        self._rx_buf = bytearray(rx_buffer_bytes)
        self._request: tuple[bytes, bool] | None = None
        self._rx_active = False
        self._rx_len_bytes = 0
        self._rx_pos_bytes = 0
        self._rx_sn = 0
        self._rx_block_left = 0
        self._rx_cr_ticks = 0
        self._tx_payload = b""
        self._tx_state = TX_IDLE
        self._tx_len_bytes = 0
        self._tx_pos_bytes = 0
        self._tx_sn = 0
        self._tx_block_size = 0
        self._tx_block_left = 0
        self._tx_stmin_ticks = 0
        self._tx_gap_ticks = 0
        self._tx_bs_ticks = 0
        self._tx_waits = 0
        self.frames_ignored = 0
        self.fifo_overflows = 0
        self.rx_aborted = 0
        self.rx_timeouts = 0
        self.rx_overflows = 0
        self.requests_dropped = 0
        self.tx_aborted = 0
        self.tx_timeouts = 0

    # ------------------------------------------------------------------ the interface
    def on_frame(self, can_id: U32, data: bytes) -> bool:
        """The receive interrupt: queue a frame of this channel for the next ``tick``. True if
        ``can_id`` is this channel's physical or functional request id (the frame is taken,
        even when the queue is full or the frame turns out useless), False for any other id."""
        if can_id == self.phys_rx_id:
            functional = False
        elif can_id == self.func_rx_id:
            functional = True
        else:
            return False
        if len(self._rx_fifo) < RX_FIFO_FRAMES:
            self._rx_fifo.append((functional, bytes(data)))
        else:
            self.fifo_overflows = _inc(self.fifo_overflows)
        return True

    def tick(self) -> list[tuple[int, bytes]]:
        """One 1 ms tick: the timers count down, the queued frames are handled in arrival
        order, a timer that ran out (and was not restarted by those frames) aborts, then the
        transmission goes on. Returns the frames to send, ``(tx_id, 8 bytes)``, in order."""
        if self.idle:
            return []  # the usual tick: nothing queued, nothing running, no timer
        out: list[bytes] = []
        self._count_down()
        frames, self._rx_fifo = self._rx_fifo, []
        for functional, data in frames:
            self._on_pdu(functional, data, out)
        self._expire()
        if self._tx_state == TX_START:
            self._tx_first(out)
        elif self._tx_state == TX_CF:
            self._tx_cfs(out)
        return [(self.tx_id, f) for f in out]

    def take_request(self) -> tuple[bytes, bool] | None:
        """The complete request received, ``(payload, functional)``, once; else None."""
        request, self._request = self._request, None
        return request

    def send(self, payload: bytes) -> bool:
        """Queue a response (1..4095 bytes): an SF, or an FF then CFs as the tester's FCs
        allow; the first frame goes out in the next ``tick``. False (nothing queued) while a
        transmission is in progress or for an empty or too long payload."""
        n = len(payload)
        if self._tx_state != TX_IDLE or n == 0 or n > MESSAGE_MAX_BYTES:
            return False
        self._tx_payload = bytes(payload)
        self._tx_len_bytes = n
        self._tx_state = TX_START
        return True

    @property
    def idle(self) -> bool:
        """No frame queued, no reception or transmission running, no timer, no request
        waiting: a tick would do nothing."""
        return (not self._rx_fifo and not self._rx_active and self._tx_state == TX_IDLE
                and self._tx_gap_ticks == 0 and self._request is None)

    @property
    def tx_busy(self) -> bool:
        """A response is queued or being sent (``send`` would refuse another)."""
        return self._tx_state != TX_IDLE

    # ------------------------------------------------------------------ timers
    def _count_down(self) -> None:
        if self._rx_active and self._rx_cr_ticks > 0:
            self._rx_cr_ticks -= 1
        if self._tx_state == TX_WAIT_FC and self._tx_bs_ticks > 0:
            self._tx_bs_ticks -= 1
        if self._tx_gap_ticks > 0:
            self._tx_gap_ticks -= 1

    def _expire(self) -> None:
        """ISO 15765-2 9.8.2: N_Cr out aborts the reception, N_Bs out the transmission. A frame
        handled in the tick its timer reached 0 arrived in time and restarted it."""
        if self._rx_active and self._rx_cr_ticks == 0:
            self.rx_timeouts = _inc(self.rx_timeouts)
            self._rx_abort()
        if self._tx_state == TX_WAIT_FC and self._tx_bs_ticks == 0:
            self.tx_timeouts = _inc(self.tx_timeouts)
            self._tx_abort()

    # ------------------------------------------------------------------ reception
    def _on_pdu(self, functional: bool, data: bytes, out: list[bytes]) -> None:
        n = len(data)
        if n == 0 or n > FRAME_BYTES:  # no N_PCI, or not a classic CAN frame
            self._ignore()
            return
        pci = data[0] >> 4
        if pci == PCI_SF:
            self._on_sf(functional, data)
        elif functional:  # ISO 15765-2: functional addressing (N_TAtype) is for SFs only
            self._ignore()
        elif pci == PCI_FF:
            self._on_ff(data, out)
        elif pci == PCI_CF:
            self._on_cf(data, out)
        elif pci == PCI_FC:
            self._on_fc(data)
        else:  # reserved N_PCI type (ISO 15765-2 9.8.3: ignored)
            self._ignore()

    def _on_sf(self, functional: bool, data: bytes) -> None:
        sf_dl = data[0] & 0xF
        if sf_dl == 0 or sf_dl > len(data) - 1:  # ISO 15765-2 9.6.2: SF_DL 0 or past the DLC
            self._ignore()
            return
        if self._rx_active and not functional:  # ISO 15765-2 9.8.3: a new SF ends a reception
            self._rx_abort()
        self._deliver(data[1:1 + sf_dl], functional)

    def _on_ff(self, data: bytes, out: list[bytes]) -> None:
        if len(data) < FRAME_BYTES:  # ISO 15765-2 9.6.3: an FF fills its frame (RX_DL = 8)
            self._ignore()
            return
        ff_dl = (data[0] & 0xF) << 8 | data[1]
        if 0 < ff_dl < FF_DL_MIN or ff_dl == 0 and not self._escape_ff_valid(data):
            self._ignore()  # ISO 15765-2 9.6.3: FF_DL < 8, or an escape that says <= 4095
            return
        if self._rx_active:  # ISO 15765-2 9.8.3: a new FF ends a reception and starts anew
            self._rx_abort()
        if ff_dl == 0 or ff_dl > self.rx_buffer_bytes:  # ISO 15765-2 9.6.5.2: FS overflow
            self.rx_overflows = _inc(self.rx_overflows)
            out.append(_fc(FS_OVFL, 0, 0))
            return
        self._rx_buf[0:FF_DATA_BYTES] = data[2:FRAME_BYTES]
        self._rx_active = True
        self._rx_len_bytes = ff_dl
        self._rx_pos_bytes = FF_DATA_BYTES
        self._rx_sn = 1  # ISO 15765-2 9.6.4: the FF is segment 0, the first CF has SN 1
        self._send_cts(out)

    def _escape_ff_valid(self, data: bytes) -> bool:
        """An FF_DL escape (a 32-bit length, for more than 4095 bytes) with a length above 4095;
        ISO 15765-2 9.6.3 ignores one that says less."""
        escape_dl: U32 = data[2] << 24 | data[3] << 16 | data[4] << 8 | data[5]
        return escape_dl > MESSAGE_MAX_BYTES

    def _on_cf(self, data: bytes, out: list[bytes]) -> None:
        if not self._rx_active:  # ISO 15765-2 9.8.3: a CF while not receiving is ignored
            self._ignore()
            return
        left = self._rx_len_bytes - self._rx_pos_bytes
        take = CF_DATA_BYTES if left > CF_DATA_BYTES else left
        if len(data) < 1 + take:  # shorter than RX_DL (last CF: than its data)
            self._ignore()
            return
        if data[0] & SN_MASK != self._rx_sn:  # ISO 15765-2 9.6.4: wrong SN aborts
            self._rx_abort()
            return
        pos = self._rx_pos_bytes
        self._rx_buf[pos:pos + take] = data[1:1 + take]
        self._rx_pos_bytes = pos + take
        self._rx_sn = (self._rx_sn + 1) & SN_MASK
        self._rx_cr_ticks = N_CR_TICKS
        if self._rx_pos_bytes == self._rx_len_bytes:
            self._rx_active = False
            self._deliver(bytes(self._rx_buf[0:self._rx_len_bytes]), False)
        elif self.block_size > 0:
            self._rx_block_left -= 1
            if self._rx_block_left == 0:  # ISO 15765-2 9.6.5.3: the block is done, next FC
                self._send_cts(out)

    def _send_cts(self, out: list[bytes]) -> None:
        out.append(_fc(FS_CTS, self.block_size, self.stmin_ms))
        self._rx_block_left = self.block_size
        self._rx_cr_ticks = N_CR_TICKS

    def _deliver(self, payload: bytes, functional: bool) -> None:
        if self._request is not None:
            self.requests_dropped = _inc(self.requests_dropped)
        self._request = (payload, functional)

    def _rx_abort(self) -> None:
        self._rx_active = False
        self.rx_aborted = _inc(self.rx_aborted)

    def _ignore(self) -> None:
        self.frames_ignored = _inc(self.frames_ignored)

    # ------------------------------------------------------------------ transmission
    def _on_fc(self, data: bytes) -> None:
        if self._tx_state != TX_WAIT_FC or len(data) < FC_BYTES:
            self._ignore()  # ISO 15765-2 9.8.3: an FC not awaited is ignored
            return
        flow_status = data[0] & 0xF
        if flow_status == FS_CTS:
            self._tx_block_size = data[1]
            self._tx_block_left = data[1]
            self._tx_stmin_ticks = stmin_ticks(data[2])
            self._tx_waits = 0
            self._tx_state = TX_CF
        elif flow_status == FS_WAIT and self._tx_waits < N_WFT_MAX:
            self._tx_waits += 1
            self._tx_bs_ticks = N_BS_TICKS  # ISO 15765-2 9.6.5.2: a WAIT restarts N_Bs
        else:  # OVFL, the WAIT past N_WFT_MAX, or a reserved FlowStatus (ISO 15765-2 9.6.5.2)
            self._tx_abort()

    def _tx_first(self, out: list[bytes]) -> None:
        n = self._tx_len_bytes
        if n <= SF_MAX_BYTES:
            out.append(_frame(bytes((PCI_SF << 4 | n,)), self._tx_payload))
            self._tx_end()
            return
        out.append(_frame(bytes((PCI_FF << 4 | n >> 8, n & 0xFF)),
                          self._tx_payload[0:FF_DATA_BYTES]))
        self._tx_pos_bytes = FF_DATA_BYTES
        self._tx_sn = 1
        self._tx_gap_ticks = 0
        self._tx_waits = 0
        self._wait_fc()

    def _tx_cfs(self, out: list[bytes]) -> None:
        """The CFs of this tick: at most MAX_CF_PER_TICK, one per STmin, none past a block.
        The STmin gap also runs across an FC: no two CFs are closer than it."""
        sent = 0
        while self._tx_state == TX_CF and self._tx_gap_ticks == 0 and sent < MAX_CF_PER_TICK:
            self._tx_cf(out)
            sent += 1

    def _tx_cf(self, out: list[bytes]) -> None:
        pos = self._tx_pos_bytes
        end = pos + CF_DATA_BYTES
        out.append(_frame(bytes((PCI_CF << 4 | self._tx_sn,)), self._tx_payload[pos:end]))
        self._tx_pos_bytes = end if end < self._tx_len_bytes else self._tx_len_bytes
        self._tx_sn = (self._tx_sn + 1) & SN_MASK
        self._tx_gap_ticks = self._tx_stmin_ticks
        if self._tx_pos_bytes == self._tx_len_bytes:
            self._tx_end()
        elif self._tx_block_size > 0:
            self._tx_block_left -= 1
            if self._tx_block_left == 0:
                self._wait_fc()

    def _wait_fc(self) -> None:
        self._tx_state = TX_WAIT_FC
        self._tx_bs_ticks = N_BS_TICKS

    def _tx_abort(self) -> None:
        self.tx_aborted = _inc(self.tx_aborted)
        self._tx_end()

    def _tx_end(self) -> None:
        self._tx_state = TX_IDLE
        self._tx_payload = b""
