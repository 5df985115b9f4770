"""COM: generic receive supervision and transmit scheduling, configured from the DBC.

Receive (:class:`ComRx`), as an ECU's CAN controller and COM stack do it:

1. ``push`` is the receive interrupt: the acceptance filter drops what the controller would
   (ids not in the RX set, 29-bit ids, remote and error frames, a length other than the DBC's,
   or the secured frame's on a SecOC bus), counting each kind; the rest is queued in a bounded
   FIFO (the oldest frame is dropped and an overrun counted when it is full).
2. ``process(tick)`` runs at the start of the base task: every queued frame, in arrival order, is
   checked and only then unpacked into its message's ``values``; a rejected frame never reaches
   the application. An authenticated message's frame (SecOC, ``canlayer.secoc``) is verified
   first (freshness value and MAC): a refused one counts as a lost frame for E2E
   (``e2e_lost``, as a bad CRC does) and fills the error bucket (4.); the E2E check
   (``canlayer.e2e``) then runs on the authentic PDU. ``receive`` does the same for one frame
   at once (the plant side, which must know at once whether the lockstep actuation arrived).
3. ``supervise(tick)``: a cyclic message whose last accepted frame is ``timeout_ticks`` or more
   old is timed out (its values are stale); its E2E state is reset so that the sender can resume
   with any counter.
4. The error bucket of each protected message (the leaky-bucket idea of opendbc/panda's
   counter checks, in the role of the AUTOSAR E2E state machine ``E2E_SM``): every frame that
   the E2E (or SecOC) check rejects adds ``E2E_ERR_INC`` to ``err_bucket``, every accepted
   frame takes ``E2E_ERR_DEC`` off (floor 0, ceiling ``E2E_ERR_LIMIT``). When the bucket reaches
   ``E2E_ERR_LIMIT`` the message is ``invalid`` (a flag the application reads, like
   ``timed_out``; counted in ``invalidations``) until the bucket has drained back to 0. A
   single rejection says little (a bit error, one lost frame); a stream that keeps being
   rejected is a sick sender or an attacker, even if every second frame gets through and the
   timeout never fires.

   With ``INC = 3``, ``DEC = 1``, ``LIMIT = 30``, for a 1 ms message:

   * an isolated rejection, or a burst of up to 9 consecutive ones from an empty bucket (27),
     never makes it invalid. A burst of n <= ``LOST_CAP`` (6) corrupted frames costs n
     rejections, a longer one n + 1 (``canlayer.e2e``), so CRC bursts of up to 8 frames and
     counter bursts of up to 9 pass; the bench's fault tests use bursts of 6 (18);
   * every second frame rejected (50 %): the bucket gains 2 per pair of frames, ``2n + 1``
     after the n-th rejection, so it is full at the 15th rejection, the 29th frame of the
     pattern: invalid 28 ms after the first rejected frame;
   * every frame rejected: invalid at the 10th rejection, 9 ms after the first one (the 10 ms
     receive timeout fires in the same tick if no frame at all is accepted);
   * a sustained rate above DEC / (INC + DEC) = 25 % fills the bucket eventually; at or below
     it, it drains;
   * once invalid, the message needs at least ``LIMIT / DEC = 30`` accepted frames with no
     further rejection (30 ms of a clean 1 ms stream) to be valid again.

Transmit (:class:`ComTx`): the messages a node sends, in tick order (DBC order, the tick-end frame
last), each due when ``tick % cycle_ticks == 0``. A message's values come from its *binding*, a
callable returning the raw values in signal order; :class:`AttrBinding` reads named variables
of an object and saturates each to the signal's DBC ``[min|max]`` (this is where the firmware's
signal map is used). The E2E fields are then filled by ``protect``, and an authenticated
message is secured (``canlayer.secoc.secure``: its next freshness value and the MAC).

Integer-only: this module runs inside the ECU tick.
"""
# fxp: tick

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence

from canlayer.codec import FrameLayout
from canlayer.e2e import (
    COUNTER_MASK,
    E2E_BAD_CRC,
    E2E_OK,
    E2eLayout,
    E2ERxState,
    e2e_check,
    e2e_lost,
    e2e_reset,
    protect,
)
from canlayer.intwidth import I32, I64, U8, U32, U32_MAX
from canlayer.secoc import SECURED_LENGTH, SecOcLayout, SecOcRxState, SecOcTx, secoc_verify, secure

RX_FIFO_DEPTH = 64  # frames; a deeper backlog than this means the tick is starved anyway
E2E_ERR_INC = 3  # error bucket: added per E2E-rejected frame (see module docstring, 4.)
E2E_ERR_DEC = 1  # taken off per accepted frame
E2E_ERR_LIMIT = 30  # a full bucket makes the message invalid until it has drained to 0


def inc_u32(n: U32) -> U32:
    """Saturating u32 increment: diagnostic counts stop at 2^32 - 1, never wrap."""
    return n + 1 if n < U32_MAX else U32_MAX


class RxMessage:
    """Supervision state and last accepted values of one received message.

    ``slots`` maps a firmware variable name to its position in ``values`` (from the signal map,
    offline); ``timeout_ticks`` 0 means not supervised (an event message).
    """

    __slots__ = ("layout", "e2e", "e2e_state", "timeout_ticks", "slots", "values",
                 "last_ok_tick", "timed_out", "timeouts", "fresh", "n_unprotected",
                 "err_bucket", "invalid", "invalidations", "secoc", "secoc_state",
                 "wire_length")

    timeout_ticks: I32
    last_ok_tick: I32
    timed_out: bool
    timeouts: U32
    fresh: bool
    n_unprotected: U32
    err_bucket: U8
    invalid: bool
    invalidations: U32
    wire_length: I32

    def __init__(self, layout: FrameLayout, e2e: E2eLayout | None, timeout_ticks: int,
                 slots: dict[str, int] | None = None, secoc: SecOcLayout | None = None) -> None:
        self.layout = layout
        self.e2e = e2e
        self.secoc = secoc  # authenticated (canlayer.secoc): checked before E2E
        self.secoc_state = SecOcRxState()
        self.wire_length = SECURED_LENGTH if secoc is not None else layout.length
        self.e2e_state = E2ERxState()
        self.timeout_ticks = timeout_ticks
        self.slots = dict(slots or {})
        self.values: tuple[int, ...] | None = None
        self.last_ok_tick = -1
        self.timed_out = True
        self.timeouts = 0
        self.fresh = False  # an accepted frame arrived in this tick
        self.n_unprotected = 0
        self.err_bucket = 0  # E2E error bucket, 0 .. E2E_ERR_LIMIT
        self.invalid = False  # the bucket filled up and has not drained yet
        self.invalidations = 0  # times the message became invalid

    def slot(self, var: str) -> int:
        """Position of the firmware variable ``var`` in ``values`` (offline lookup)."""
        if var in self.slots:
            return self.slots[var]
        return self.layout.index(var)

    def __repr__(self) -> str:
        return f"RxMessage({self.layout.name}, timeout={self.timeout_ticks})"


class ComRx:
    """Acceptance filter, RX FIFO, E2E checks and timeouts of one node (see module docstring)."""

    fifo_depth: I32
    fifo_overruns: U32
    filtered_id: U32
    filtered_format: U32
    filtered_length: U32

    def __init__(self, messages: Sequence[RxMessage], fifo_depth: int = RX_FIFO_DEPTH) -> None:
        self.by_id = {m.layout.frame_id: m for m in messages}
        self.by_name = {m.layout.name: m for m in messages}
        self.fifo: deque[tuple[RxMessage, bytes]] = deque()
        self.fifo_depth = fifo_depth
        self.fifo_overruns = 0
        self.filtered_id = 0  # not in the RX set: a controller's acceptance filter drops these
        self.filtered_format = 0  # 29-bit id, remote or error frame
        self.filtered_length = 0  # DLC differs from the DBC's

    def __getitem__(self, name: str) -> RxMessage:
        return self.by_name[name]

    def _accept(self, frame_id: int, data: bytes, extended: bool, remote: bool,
                error: bool) -> RxMessage | None:
        """The acceptance filter: the message to deliver ``data`` to, or None (counted)."""
        if extended or remote or error:
            self.filtered_format = inc_u32(self.filtered_format)
            return None
        m = self.by_id.get(frame_id)
        if m is None:
            self.filtered_id = inc_u32(self.filtered_id)
            return None
        if len(data) != m.wire_length:
            self.filtered_length = inc_u32(self.filtered_length)
            return None
        return m

    def push(self, frame_id: int, data: bytes, extended: bool = False,
             remote: bool = False, error: bool = False) -> None:
        """Receive interrupt: filter and queue one frame for the next ``process``."""
        m = self._accept(frame_id, data, extended, remote, error)
        if m is None:
            return
        fifo = self.fifo
        if len(fifo) >= self.fifo_depth:
            fifo.popleft()
            self.fifo_overruns = inc_u32(self.fifo_overruns)
        fifo.append((m, data))

    def _check(self, m: RxMessage, data: bytes, tick: int) -> bool:
        secoc = m.secoc
        if secoc is not None:
            if not secoc_verify(m.secoc_state, data, secoc):
                # lost to the layer below, like a frame with a bad CRC: it widens the E2E
                # counter window (a burst costs only its own frames) and fills the bucket
                e2e_lost(m.e2e_state)
                e2e_error(m)
                return False
            data = data[:secoc.auth_length]
        e2e = m.e2e
        if e2e is None:
            m.n_unprotected = inc_u32(m.n_unprotected)
        elif e2e_check(m.e2e_state, data, e2e) != E2E_OK:
            e2e_error(m)
            return False
        else:
            e2e_good(m)
        m.values = m.layout.unpack(data)
        m.last_ok_tick = tick
        m.timed_out = False
        m.fresh = True
        return True

    def process(self, tick: int) -> None:
        """Start of the base task: check and deliver every queued frame, then the timeouts."""
        for m in self.by_id.values():
            m.fresh = False
        fifo = self.fifo
        while fifo:
            m, data = fifo.popleft()
            self._check(m, data, tick)
        self.supervise(tick)

    def receive(self, frame_id: int, data: bytes, tick: int, extended: bool = False,
                remote: bool = False, error: bool = False) -> RxMessage | None:
        """Filter, check and deliver one frame now; returns its message if it was accepted."""
        m = self._accept(frame_id, data, extended, remote, error)
        if m is None or not self._check(m, data, tick):
            return None
        return m

    def supervise(self, tick: int) -> None:
        for m in self.by_id.values():
            if (m.timeout_ticks and not m.timed_out
                    and tick - m.last_ok_tick >= m.timeout_ticks):
                m.timed_out = True
                m.timeouts = inc_u32(m.timeouts)
                e2e_reset(m.e2e_state)

    # ------------------------------------------------------------------ diagnostics
    def rejected_crc(self) -> int:
        n = 0
        for m in self.by_id.values():
            n += m.e2e_state.n_bad_crc
        return n

    def rejected_counter(self) -> int:
        n = 0
        for m in self.by_id.values():
            n += m.e2e_state.n_repeated + m.e2e_state.n_wrong_sequence
        return n

    def rejected_mac(self) -> int:
        """Frames refused by SecOC (wrong MAC, a replayed freshness value, wrong length)."""
        n = 0
        for m in self.by_id.values():
            n += m.secoc_state.n_mac_fail
        return n

    def rejected(self) -> int:
        """Every rejection of every received message: E2E (bad CRC, repeated, wrong sequence)
        and SecOC (MAC)."""
        n = 0
        for m in self.by_id.values():
            n += m.e2e_state.rejected() + m.secoc_state.n_mac_fail
        return n

    def invalidations(self) -> int:
        n = 0
        for m in self.by_id.values():
            n += m.invalidations
        return n

    def conflicts(self) -> int:
        """Repeated counters with other content than the accepted frame (``canlayer.e2e``)."""
        n = 0
        for m in self.by_id.values():
            n += m.e2e_state.n_conflict
        return n

    def resyncs(self) -> int:
        """Frames accepted by moving to a new counter sequence (``canlayer.e2e``)."""
        n = 0
        for m in self.by_id.values():
            n += m.e2e_state.n_resync
        return n

    def timeouts(self) -> int:
        n = 0
        for m in self.by_id.values():
            n += m.timeouts
        return n

    def filtered(self) -> int:
        return self.filtered_id + self.filtered_format + self.filtered_length


def e2e_error(m: RxMessage) -> None:
    """One E2E-rejected frame of ``m``: fill its error bucket; full means invalid."""
    level: I32 = m.err_bucket + E2E_ERR_INC
    if level >= E2E_ERR_LIMIT:
        level = E2E_ERR_LIMIT
        if not m.invalid:
            m.invalid = True
            m.invalidations = inc_u32(m.invalidations)
    m.err_bucket = level


def e2e_good(m: RxMessage) -> None:
    """One accepted frame of ``m``: drain its error bucket; empty means valid again."""
    level: I32 = m.err_bucket - E2E_ERR_DEC
    if level <= 0:
        level = 0
        m.invalid = False
    m.err_bucket = level


Binding = Callable[[], Sequence[int]]


class AttrBinding:
    """TX values read from named integer variables of ``source``, saturated to the DBC range.

    ``entries`` holds ``(index, variable, lo_raw, hi_raw)`` per bound signal (built offline from
    a signal map); the E2E positions stay 0 for ``protect`` to fill. ``saturations`` counts the
    values that had to be clamped (a sender whose variable left the signal's range).
    """

    __slots__ = ("source", "entries", "n_values", "saturations")

    n_values: I32
    saturations: U32

    def __init__(self, source: object, entries: Sequence[tuple[int, str, int, int]],
                 n_values: int) -> None:
        self.source = source
        self.entries = tuple(entries)
        self.n_values = n_values
        self.saturations = 0

    def __call__(self) -> list[int]:
        out = [0] * self.n_values
        src = self.source
        for i, var, lo, hi in self.entries:
            v: I64 = getattr(src, var)
            if v < lo:
                v = lo
                self.saturations = inc_u32(self.saturations)
            elif v > hi:
                v = hi
                self.saturations = inc_u32(self.saturations)
            out[i] = v
        return out


class TxMessage:
    """One transmitted message: its schedule (``period`` ticks), alive counter and binding."""

    __slots__ = ("layout", "e2e", "period", "counter", "sent", "binding", "tick_end", "stopped",
                 "secoc", "secoc_tx")

    period: I32
    counter: I32
    sent: U32
    tick_end: bool
    stopped: bool  # UDS CommunicationControl: not sent, its alive counter does not move

    def __init__(self, layout: FrameLayout, e2e: E2eLayout | None, period: int,
                 binding: Binding | None = None, tick_end: bool = False,
                 secoc: SecOcLayout | None = None) -> None:
        self.layout = layout
        self.e2e = e2e
        self.secoc = secoc  # authenticated (canlayer.secoc): secured after E2E protection
        self.secoc_tx = SecOcTx()
        self.period = period
        self.counter = 0
        self.sent = 0
        self.binding = binding
        self.tick_end = tick_end
        self.stopped = False

    def __repr__(self) -> str:
        return f"TxMessage({self.layout.name}, every {self.period} ticks)"


class ComTx:
    """Cyclic transmission of one node's messages, in the order given (tick-end last)."""

    def __init__(self, messages: Sequence[TxMessage]) -> None:
        self.messages = tuple(messages)
        self.by_name = {m.layout.name: m for m in self.messages}
        self.out: list[tuple[int, bytearray]] = []  # the frames of the last ``run``

    def __getitem__(self, name: str) -> TxMessage:
        return self.by_name[name]

    def encode(self, m: TxMessage, values: Sequence[int], counter: int = -1) -> bytearray:
        """Pack and protect one frame (and secure it, if it is authenticated). ``counter`` -1
        uses and advances the message's alive counter; any other value is sent as is and the
        counter is left alone (a fault injection that repeats a counter). A secured frame
        whose freshness counter is used up comes back empty (``canlayer.secoc``)."""
        data = m.layout.pack(values)
        e2e = m.e2e
        if e2e is not None:
            if counter < 0:
                counter = m.counter
                m.counter = (counter + 1) & COUNTER_MASK
            protect(data, counter, e2e)
        secoc = m.secoc
        if secoc is not None:
            fv: I64 = m.secoc_tx.next_fv()
            if fv < 0:
                return bytearray()
            data = secure(data, fv, secoc)
        m.sent = inc_u32(m.sent)
        return data

    def run(self, tick: int) -> None:
        """The transmit task of a tick: ``out`` becomes the frames due at ``tick``."""
        out = self.out
        out.clear()
        self.frames(tick, out)

    def frames(self, tick: int, out: list[tuple[int, bytearray]]) -> None:
        """Append ``(frame_id, data)`` of every message due at ``tick`` to ``out``."""
        for m in self.messages:
            if tick % m.period == 0 and m.binding is not None and not m.stopped:
                data = self.encode(m, m.binding())
                if data:
                    out.append((m.layout.frame_id, data))


__all__ = [
    "AttrBinding", "Binding", "ComRx", "ComTx", "E2E_BAD_CRC", "E2E_ERR_DEC", "E2E_ERR_INC",
    "E2E_ERR_LIMIT", "RX_FIFO_DEPTH", "RxMessage", "TxMessage", "e2e_error", "e2e_good",
]
