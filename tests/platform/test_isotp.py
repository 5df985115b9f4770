"""The ECU's ISO-TP server (firmware/common/isotp.py) against a real ISO-TP tester.

Live tests: the tester is can-isotp's ``NotifierBasedCanStack`` on one python-can ``virtual``
bus, the ECU an :class:`EcuLoop` on another of the same channel that every ~1 ms of wall time
feeds the frames it read to ``on_frame``, runs ``tick()``, sends what it returns and answers a
complete request (``b"\\x40" + request`` unless a test says otherwise). The tester's timing is
wall time, the server's is ticks; every frame the ECU read or sent is logged with its tick, so
the assertions on pacing (blocks, STmin, CFs per tick) are on the server's side, exact.

Hand-driven tests call ``on_frame``/``tick()`` directly: the timeouts (N_Cr, N_Bs) to the
tick, the flow-control cases a tester does not produce, malformed frames, and a property test of
random frames. The live session is replayed tick for tick into fresh servers: same output.
All of it runs in the width-checked mode (tests/conftest.py) and must record no violation.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import can
import isotp
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canlayer import checked
from firmware.common import isotp as fw_isotp
from firmware.common.isotp import (
    MAX_CF_PER_TICK,
    N_BS_TICKS,
    N_CR_TICKS,
    N_WFT_MAX,
    RX_FIFO_FRAMES,
    STMIN_MAX_MS,
    IsoTpServer,
    stmin_ticks,
)

PHYS, RESP, FUNC, OTHER = 0x7E0, 0x7E8, 0x7DF, 0x123
PAD = 0xCC
RX_BUFFER_BYTES = 512
_channels = itertools.count()

Frame = tuple[int, bytes]
Respond = Callable[[bytes, bool], bytes]


def echo(request: bytes, functional: bool) -> bytes:
    return b"\x40" + request


def pattern(n: int, seed: int = 0) -> bytes:
    return bytes((i * 7 + seed) & 0xFF for i in range(n))


def padded(*head: int) -> bytes:
    return bytes(head) + bytes([PAD]) * (8 - len(head))


def server(**kw: int) -> IsoTpServer:
    return IsoTpServer(PHYS, RESP, FUNC, RX_BUFFER_BYTES, **kw)


def ecu_step(srv: IsoTpServer, frames: list[Frame], respond: Respond) -> list[Frame]:
    """One ECU tick as the firmware will run it: the receive interrupts, the tick, the UDS
    server (here: ``respond``) answering a complete request."""
    for can_id, data in frames:
        srv.on_frame(can_id, data)
    out = srv.tick()
    request = srv.take_request()
    if request is not None:
        assert srv.send(respond(*request))
    return out


@pytest.fixture(autouse=True)
def _no_width_violation() -> Iterator[None]:
    assert checked.is_checked(fw_isotp)
    checked.reset()
    yield
    assert checked.violations() == []


# --------------------------------------------------------------------------- the live bench
class EcuLoop:
    """The ECU side: a thread ticking about every 1 ms of wall time (late ticks are not caught
    up: the server only counts ticks). ``rx``/``tx``: ``(tick, id, data)`` of every frame."""

    def __init__(self, channel: str, srv: IsoTpServer, respond: Respond) -> None:
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.server = srv
        self.respond = respond
        self.rx: list[tuple[int, int, bytes]] = []
        self.tx: list[tuple[int, int, bytes]] = []
        self.error: Exception | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        deadline = time.perf_counter()
        t = 0
        try:
            while not self._stop.is_set():
                frames = []
                while (msg := self.bus.recv(0)) is not None:
                    frames.append((msg.arbitration_id, bytes(msg.data)))
                self.rx += [(t, i, d) for i, d in frames]
                for can_id, data in ecu_step(self.server, frames, self.respond):
                    self.bus.send(can.Message(arbitration_id=can_id, data=data,
                                              is_extended_id=False))
                    self.tx.append((t, can_id, data))
                t += 1
                deadline += 0.001
                delay = deadline - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                else:
                    deadline = time.perf_counter()
        except Exception as exc:  # reported by stop()
            self.error = exc

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.bus.shutdown()
        assert self.error is None, repr(self.error)

    def script(self) -> list[list[Frame]]:
        """The frames the ECU read, per tick (the replay script)."""
        ticks: list[list[Frame]] = [[] for _ in range(max(t for t, _, _ in self.tx) + 1)]
        for t, can_id, data in self.rx:
            if t < len(ticks):
                ticks[t].append((can_id, data))
        return ticks


@dataclass
class Live:
    ecu: EcuLoop
    tester: isotp.NotifierBasedCanStack
    errors: list[Exception]

    def request(self, payload: bytes, timeout_s: float = 3) -> bytes | None:
        self.tester.send(payload)
        return self.tester.recv(block=True, timeout=timeout_s)


def make_tester(channel: str, txid: int, errors: list[Exception],
                **params: int) -> tuple[isotp.NotifierBasedCanStack, Callable[[], None]]:
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    notifier = can.Notifier(bus, [], timeout=0.05)  # its thread polls: a quick stop
    stack = isotp.NotifierBasedCanStack(
        bus, notifier, address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid,
                                             rxid=RESP),
        error_handler=errors.append,
        params={"tx_padding": PAD, "blocking_send": False, "stmin": 0, "blocksize": 0,
                **params})
    stack.start()

    def close() -> None:
        stack.stop()
        notifier.stop()
        bus.shutdown()

    return stack, close


@contextlib.contextmanager
def live(srv: IsoTpServer | None = None, respond: Respond = echo,
         **tester_params: int) -> Iterator[Live]:
    channel = f"isotp-test-{next(_channels)}"
    ecu = EcuLoop(channel, srv or server(), respond)
    errors: list[Exception] = []
    tester, close = make_tester(channel, PHYS, errors, **tester_params)
    ecu.start()
    try:
        yield Live(ecu, tester, errors)
    finally:
        close()
        ecu.stop()
    assert all(len(d) == 8 and can_id == RESP for _, can_id, d in ecu.tx)


def wait_until(cond: Callable[[], bool], timeout_s: float = 3) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.002)
    return True


def kind(data: bytes) -> int:
    return data[0] >> 4


def cfs(log: list[tuple[int, int, bytes]]) -> list[tuple[int, bytes]]:
    return [(t, d) for t, _, d in log if kind(d) == 2]


def merged(ecu: EcuLoop) -> list[tuple[int, str, bytes]]:
    """rx and tx in the order the server saw them (a tick's frames in, then its frames out)."""
    events = [(t, 0, k, "rx", d) for k, (t, _, d) in enumerate(ecu.rx)]
    events += [(t, 1, k, "tx", d) for k, (t, _, d) in enumerate(ecu.tx)]
    return [(t, who, d) for t, _, _, who, d in sorted(events)]


def cf_blocks(ecu: EcuLoop, cf_from: str) -> list[list[int]]:
    """The ticks of the CFs ``cf_from`` sent ("rx": the tester, "tx": the server), per block:
    between successive FCs of the other side."""
    blocks: list[list[int]] = []
    for t, who, d in merged(ecu):
        if kind(d) == 3 and who != cf_from:
            blocks.append([])
        elif kind(d) == 2 and who == cf_from:
            blocks[-1].append(t)
    return blocks


# --------------------------------------------------------------------------- live tests
def test_single_frames_both_ways() -> None:
    with live() as b:
        assert b.request(b"\x3e\x00") == b"\x40\x3e\x00"
    assert b.errors == []
    assert [d for _, _, d in b.ecu.rx] == [padded(0x02, 0x3E, 0x00)]
    assert [d for _, _, d in b.ecu.tx] == [padded(0x03, 0x40, 0x3E, 0x00)]


def test_multi_frame_request_300_and_response_600_sn_wraps() -> None:
    request = pattern(300, 3)
    with live(respond=lambda req, f: (b"\x40" + req * 2)[:600]) as b:
        assert b.request(request) == (b"\x40" + request * 2)[:600]
    assert b.errors == []
    rx_cf, tx_cf = cfs(b.ecu.rx), cfs(b.ecu.tx)
    assert len(rx_cf) == 42 and len(tx_cf) == 85  # (300 - 6) / 7 and (600 - 6) / 7, rounded up
    for frames in (rx_cf, tx_cf):  # SN 1..15, 0, 1..
        assert [d[0] & 0xF for _, d in frames] == [(k + 1) & 0xF for k in range(len(frames))]
    fcs = [d for _, _, d in b.ecu.tx if kind(d) == 3]
    assert fcs == [padded(0x30, 0, 0)]  # BS 0: one FC for the whole request
    assert [d[:2] for _, _, d in b.ecu.tx if kind(d) == 1] == [b"\x12\x58"]  # FF_DL 600
    per_tick = [sum(1 for t, _ in tx_cf if t == tick) for tick in sorted({t for t, _ in tx_cf})]
    assert per_tick == [MAX_CF_PER_TICK] * 21 + [1]  # the tester's STmin 0: 4 CFs a tick


def test_tester_block_size_4_and_stmin_2ms_are_honoured() -> None:
    with live(respond=lambda req, f: pattern(600, 1), blocksize=4, stmin=2) as b:
        assert b.request(b"\x22\xf1\x89") == pattern(600, 1)
    assert b.errors == []
    blocks = cf_blocks(b.ecu, "tx")
    # 22 FCs of the tester (after the FF and after each block of 4), 85 CFs
    assert [len(block) for block in blocks] == [4] * 21 + [1]
    assert {d for _, _, d in b.ecu.rx if kind(d) == 3} == {padded(0x30, 4, 2)}
    # one CF every 2 ticks inside a block, and never closer across an FC either
    assert all(later - t == 2 for block in blocks for t, later in itertools.pairwise(block))
    ticks = [t for block in blocks for t in block]
    assert min(later - t for t, later in itertools.pairwise(ticks)) >= 2


def test_server_block_size_8_is_honoured_by_the_tester() -> None:
    request = pattern(300, 5)
    with live(server(block_size=8)) as b:
        assert b.request(request) == b"\x40" + request
    assert b.errors == []
    server_fcs = [d for _, _, d in b.ecu.tx if kind(d) == 3]
    assert server_fcs == [padded(0x30, 8, 0)] * 6  # after the FF and CFs 8, 16, 24, 32, 40
    assert [len(block) for block in cf_blocks(b.ecu, "rx")] == [8, 8, 8, 8, 8, 2]


def test_request_longer_than_the_buffer_gets_overflow_then_a_request_works() -> None:
    with live() as b:
        b.tester.send(pattern(RX_BUFFER_BYTES + 88))
        assert wait_until(lambda: bool(b.errors))  # can-isotp reports it, then stops sending
        assert [type(e) for e in b.errors] == [isotp.errors.OverflowError]
        assert wait_until(lambda: not b.tester.transmitting())
        assert b.request(b"\x3e\x00") == b"\x40\x3e\x00"
    assert b.ecu.server.rx_overflows == 1
    assert [d for _, _, d in b.ecu.tx if kind(d) == 3] == [padded(0x32, 0, 0)]
    assert len(b.errors) == 1  # nothing more after the overflow


def test_functional_sf_is_accepted_functional_ff_ignored() -> None:
    seen: list[tuple[bytes, bool]] = []

    def respond(req: bytes, functional: bool) -> bytes:
        seen.append((req, functional))
        return b"\x40" + req

    with live(respond=respond) as b:
        errors: list[Exception] = []
        func, close = make_tester(b.ecu.channel, FUNC, errors)
        try:
            func.send(b"\x3e\x00", target_address_type=isotp.TargetAddressType.Functional)
            assert func.recv(block=True, timeout=3) == b"\x40\x3e\x00"
            # the physical tester listens on the response id too
            assert b.tester.recv(block=True, timeout=3) == b"\x40\x3e\x00"
            raw = can.Bus(interface="virtual", channel=b.ecu.channel,
                          receive_own_messages=False)
            sent = len(b.ecu.tx)
            for data in (bytes([0x10, 20]) + pattern(6), padded(0x21, 1, 2), padded(0x30, 0, 0)):
                raw.send(can.Message(arbitration_id=FUNC, data=data, is_extended_id=False))
            assert wait_until(lambda: b.ecu.server.frames_ignored == 3)
            time.sleep(0.05)
            raw.shutdown()
            assert len(b.ecu.tx) == sent  # no FC for the functional FF, nothing else either
            assert b.request(b"\x10\x03") == b"\x40\x10\x03"
        finally:
            close()
    assert seen == [(b"\x3e\x00", True), (b"\x10\x03", False)]
    assert errors == [] and b.errors == []


def test_replaying_a_live_session_gives_the_same_frames() -> None:
    """Determinism: the frames the ECU read in a live session (SF, a 300-byte request in blocks
    of 8 with STmin 1 ms, a 600-byte response in the tester's blocks of 4 at 2 ms, an
    overflow), fed again at the same ticks into fresh servers, give the same frames at the same
    ticks, twice."""
    def respond(req: bytes, f: bool) -> bytes:
        return pattern(600, 9) if req[0] == 0x22 else b"\x40" + req

    with live(server(block_size=8, stmin_ms=1), respond, blocksize=4, stmin=2) as b:
        assert b.request(b"\x3e\x00") == b"\x40\x3e\x00"
        assert b.request(pattern(300, 2)) == b"\x40" + pattern(300, 2)
        assert b.request(b"\x22\xf1\x89") == pattern(600, 9)
        b.tester.send(pattern(RX_BUFFER_BYTES + 1))
        assert wait_until(lambda: bool(b.errors) and not b.tester.transmitting())
        assert b.request(b"\x3e\x00") == b"\x40\x3e\x00"
    assert [type(e) for e in b.errors] == [isotp.errors.OverflowError]
    script = b.ecu.script()
    runs = []
    for _ in range(2):
        srv = server(block_size=8, stmin_ms=1)
        runs.append([(t, i, d) for t, frames in enumerate(script)
                     for i, d in ecu_step(srv, frames, respond)])
    assert runs[0] == runs[1] == b.ecu.tx


# --------------------------------------------------------------------------- hand-driven
def feed(srv: IsoTpServer, *frames: bytes, can_id: int = PHYS) -> list[bytes]:
    """Receive ``frames`` on ``can_id`` and run one tick; the data of the frames sent."""
    for data in frames:
        assert srv.on_frame(can_id, data)
    out = srv.tick()
    assert all(i == RESP and len(d) == 8 for i, d in out)
    return [d for _, d in out]


def ticks(srv: IsoTpServer, n: int) -> list[bytes]:
    return [d for _ in range(n) for _, d in srv.tick()]


def ff(length: int, data: bytes) -> bytes:
    return bytes([0x10 | length >> 8, length & 0xFF]) + data[:6]


def cf(sn: int, data: bytes) -> bytes:
    return (bytes([0x20 | sn & 0xF]) + data + bytes([PAD]) * 7)[:8]


def receive(srv: IsoTpServer, payload: bytes) -> list[bytes]:
    """A whole physical request, one frame a tick; the server's frames."""
    if len(payload) <= 7:
        return feed(srv, padded(len(payload), *payload))
    out = feed(srv, ff(len(payload), payload))
    for k, pos in enumerate(range(6, len(payload), 7)):
        out += feed(srv, cf(k + 1, payload[pos:pos + 7]))
    return out


def respond_to(srv: IsoTpServer, payload: bytes, stmin: int = 0) -> bytes:
    """``send(payload)``, the tester's single FC CTS; the payload as the CFs carried it."""
    assert srv.send(payload)
    first = feed(srv)[0]
    if kind(first) == 0:
        return first[1:1 + first[0]]
    got = first[2:8]
    out = feed(srv, padded(0x30, 0, stmin))
    while True:
        got += b"".join(d[1:] for d in out)
        if not srv.tx_busy:
            return got[:len(payload)]
        out = feed(srv)


def test_n_cr_no_cf_for_1000_ticks_aborts_and_a_new_request_works() -> None:
    srv = server()
    assert feed(srv, ff(20, pattern(20))) == [padded(0x30, 0, 0)]
    ticks(srv, N_CR_TICKS - 1)
    assert srv.rx_timeouts == 0
    assert feed(srv) == [] and srv.rx_timeouts == 1 and srv.rx_aborted == 1
    assert feed(srv, cf(1, pattern(7))) == [] and srv.frames_ignored == 1  # not receiving
    assert srv.take_request() is None
    receive(srv, pattern(40, 4))
    assert srv.take_request() == (pattern(40, 4), False)


def test_n_cr_a_cf_in_the_1000th_tick_is_in_time() -> None:
    srv = server()
    payload = pattern(20)
    feed(srv, ff(20, payload))
    ticks(srv, N_CR_TICKS - 1)
    feed(srv, cf(1, payload[6:13]))  # restarts N_Cr
    ticks(srv, N_CR_TICKS - 1)
    feed(srv, cf(2, payload[13:20]))
    assert srv.take_request() == (payload, False) and srv.rx_timeouts == 0


def test_server_block_size_sends_an_fc_per_block() -> None:
    srv = server(block_size=2, stmin_ms=5)
    out = receive(srv, pattern(6 + 7 * 5))
    assert out == [padded(0x30, 2, 5)] * 3  # after the FF, CF 2 and CF 4; none after CF 5
    assert srv.take_request() == (pattern(41), False)


def test_a_new_sf_or_ff_aborts_a_reception() -> None:
    srv = server()
    feed(srv, ff(20, pattern(20)), cf(1, pattern(20)[6:13]))
    feed(srv, padded(0x02, 0x3E, 0x00), can_id=FUNC)  # functional: does not abort
    assert srv.take_request() == (b"\x3e\x00", True) and srv.rx_aborted == 0
    feed(srv, padded(0x01, 0x3E))
    assert srv.take_request() == (b"\x3e", False) and srv.rx_aborted == 1
    assert feed(srv, cf(2, pattern(20)[13:20])) == [] and srv.frames_ignored == 1
    new = pattern(30, 8)
    feed(srv, ff(20, pattern(20)))
    assert receive(srv, new) == [padded(0x30, 0, 0)]  # the second FF restarts
    assert srv.take_request() == (new, False) and srv.rx_aborted == 2


def test_wrong_sn_aborts_the_reception() -> None:
    srv = server()
    feed(srv, ff(20, pattern(20)), cf(2, pattern(7)))
    assert srv.rx_aborted == 1
    feed(srv, cf(1, pattern(7)))
    assert srv.frames_ignored == 1 and srv.take_request() is None


@pytest.mark.parametrize(("frames", "answer"), [
    ([b""], []),  # no N_PCI
    ([padded(0x00, 1)], []),  # SF_DL 0
    ([bytes([0x03, 1, 2])], []),  # SF_DL past the DLC
    ([padded(0x08)], []),  # SF_DL 8 in a classic frame
    ([bytes([0x10, 20, 1, 2, 3, 4, 5])], []),  # FF shorter than 8 bytes
    ([padded(0x10, 7, 1, 2, 3, 4, 5, 6)], []),  # FF_DL < 8
    ([padded(0x10, 0, 0, 0, 0x0F, 0xFF)], []),  # escape saying 4095: ignored
    ([padded(0x40, 1, 2)], []),  # reserved N_PCI type
    ([padded(0x30, 0, 0)], []),  # FC while not sending
    ([bytes([0x02, 1, 2]) + bytes(7)], []),  # 10 bytes: not classic CAN
])
def test_malformed_frames_are_ignored(frames: list[bytes], answer: list[bytes]) -> None:
    srv = server()
    assert feed(srv, *frames) == answer
    assert srv.frames_ignored == len(frames) and srv.take_request() is None
    receive(srv, b"\x3e\x00")
    assert srv.take_request() == (b"\x3e\x00", False)


def test_short_sf_and_short_last_cf_are_fine_when_the_pci_fits() -> None:
    srv = server()
    feed(srv, bytes([0x02, 0x3E, 0x00]))  # an unpadded SF
    assert srv.take_request() == (b"\x3e\x00", False)
    feed(srv, ff(9, pattern(9)))
    feed(srv, bytes([0x21]) + pattern(9)[6:8])  # last CF one byte short: ignored
    assert srv.frames_ignored == 1
    feed(srv, bytes([0x21]) + pattern(9)[6:9])  # exactly its data: accepted
    assert srv.take_request() == (pattern(9), False)


@pytest.mark.parametrize("ff_head", [
    bytes([0x12, 0x01]),  # FF_DL 513 > 512
    bytes([0x10, 0x00, 0, 0, 0x10, 0x00]),  # escape: 4096
])
def test_too_long_requests_get_fc_overflow(ff_head: bytes) -> None:
    srv = server()
    assert feed(srv, (ff_head + pattern(8))[:8]) == [padded(0x32, 0, 0)]
    assert srv.rx_overflows == 1
    assert feed(srv, cf(1, pattern(7))) == [] and srv.frames_ignored == 1


def test_a_newer_request_replaces_an_untaken_one() -> None:
    srv = server()
    feed(srv, padded(0x01, 0x11), padded(0x01, 0x22))
    assert srv.take_request() == (b"\x22", False) and srv.requests_dropped == 1
    assert srv.take_request() is None


def test_receive_queue_overflow_and_other_ids() -> None:
    srv = server()
    assert not srv.on_frame(OTHER, padded(0x01, 0x11)) and not srv.on_frame(RESP, b"\x01\x11")
    for _ in range(RX_FIFO_FRAMES):
        assert srv.on_frame(PHYS, padded(0x01, 0x11))
    assert srv.on_frame(PHYS, padded(0x01, 0x22))  # taken, but lost: the queue is full
    srv.tick()
    assert srv.fifo_overflows == 1 and srv.take_request() == (b"\x11", False)
    assert srv.requests_dropped == RX_FIFO_FRAMES - 1
    assert IsoTpServer(PHYS, RESP, None, 8).on_frame(FUNC, padded(0x01, 0x11)) is False


@pytest.mark.parametrize("args", [
    (PHYS, RESP, FUNC, 7), (PHYS, RESP, FUNC, 4096), (PHYS, RESP, FUNC, 8, 256),
    (PHYS, RESP, FUNC, 8, 0, 128), (PHYS, PHYS, FUNC, 8), (PHYS, RESP, RESP, 8),
])
def test_bad_parameters_are_refused_when_built(args: tuple[int, ...]) -> None:
    with pytest.raises(ValueError):
        IsoTpServer(*args)


@pytest.mark.parametrize(("n", "first"), [
    (1, padded(0x01, 0)), (7, padded(0x07, 0, 7, 14, 21, 28, 35, 42)),
    (8, padded(0x10, 8, 0, 7, 14, 21, 28, 35)), (4095, padded(0x1F, 0xFF, 0, 7, 14, 21, 28, 35)),
])
def test_send_sf_or_ff(n: int, first: bytes) -> None:
    srv = server()
    assert respond_to(srv, pattern(n)) == pattern(n)
    assert not srv.tx_busy and srv.tx_aborted == 0
    srv.send(pattern(n))
    assert feed(srv)[0] == first


def test_send_refuses_empty_too_long_and_busy() -> None:
    srv = server()
    assert not srv.send(b"") and not srv.send(bytes(4096)) and not srv.tx_busy
    assert srv.send(pattern(20)) and srv.tx_busy and not srv.send(b"\x01")


def test_n_bs_no_fc_for_1000_ticks_aborts() -> None:
    srv = server()
    srv.send(pattern(20))
    feed(srv)  # the FF
    assert ticks(srv, N_BS_TICKS - 1) == [] and srv.tx_busy
    feed(srv)
    assert not srv.tx_busy and srv.tx_timeouts == 1 and srv.tx_aborted == 1
    assert respond_to(srv, pattern(9)) == pattern(9)  # the next response goes out


def test_fc_wait_restarts_n_bs_up_to_n_wft_max() -> None:
    srv = server()
    srv.send(pattern(20))
    feed(srv)
    for _ in range(N_WFT_MAX):
        ticks(srv, N_BS_TICKS - 1)
        assert feed(srv, padded(0x31, 0, 0)) == [] and srv.tx_busy  # restarts N_Bs
    out = feed(srv, padded(0x30, 0, 0))
    assert [d[0] for d in out] == [0x21, 0x22] and not srv.tx_busy and srv.tx_aborted == 0
    srv.send(pattern(20))
    feed(srv)
    for _ in range(N_WFT_MAX):
        feed(srv, padded(0x31, 0, 0))
    assert srv.tx_busy
    feed(srv, padded(0x31, 0, 0))  # one WAIT too many
    assert not srv.tx_busy and srv.tx_aborted == 1


@pytest.mark.parametrize("flow_status", [0x32, 0x33, 0x3F])
def test_fc_overflow_or_invalid_flow_status_aborts(flow_status: int) -> None:
    srv = server()
    srv.send(pattern(20))
    feed(srv)
    assert feed(srv, padded(flow_status, 0, 0)) == [] and not srv.tx_busy
    assert srv.tx_aborted == 1


@pytest.mark.parametrize(("stmin", "expected"), [
    (0x00, 0), (0x01, 1), (0x02, 2), (0x7F, 127), (0x80, 127), (0xF0, 127), (0xF1, 1),
    (0xF9, 1), (0xFA, 127), (0xFF, 127),
])
def test_stmin_in_ticks(stmin: int, expected: int) -> None:
    assert stmin_ticks(stmin) == expected


@pytest.mark.parametrize(("stmin", "per_tick"), [
    (0x00, [MAX_CF_PER_TICK] * 5 + [3]),  # 23 CFs: 4 a tick
    (0xF5, [1] * 23),  # 500 us: one a tick
    (0x03, [1, 0, 0] * 22 + [1]),  # 3 ms
])
def test_tx_pacing_by_stmin(stmin: int, per_tick: list[int]) -> None:
    srv = server()
    payload = pattern(6 + 7 * 23)
    srv.send(payload)
    feed(srv)
    counts = [len(feed(srv, padded(0x30, 0, stmin)))]
    while srv.tx_busy:
        counts.append(len(feed(srv)))
    assert counts == per_tick


def test_tx_blocks_and_reserved_stmin() -> None:
    srv = server()
    srv.send(pattern(6 + 7 * 3))
    feed(srv)
    assert len(feed(srv, padded(0x30, 2, 0x80))) == 1  # BS 2, reserved STmin: 127 ms
    assert ticks(srv, 126) == [] and len(feed(srv)) == 1  # the block's 2nd CF
    assert ticks(srv, 200) == [] and srv.tx_busy  # waiting for the next FC
    assert feed(srv, padded(0x30, 0, 0)) == [cf(3, pattern(27)[20:27])]
    assert feed(srv, padded(0x30, 0, 0)) == [] and srv.frames_ignored == 1  # not awaited


# --------------------------------------------------------------------------- random frames
def _pdu(head: bytes, tail: bytes) -> bytes:
    return (head + tail)[:8]


IDS = st.sampled_from([PHYS, PHYS, FUNC, OTHER, RESP])
DATA = st.one_of(  # anything, and frames with a plausible N_PCI (any length, SN, FS, STmin)
    st.binary(max_size=8),
    st.builds(lambda n, tail: _pdu(bytes([n]), tail), st.integers(0, 8), st.binary(max_size=8)),
    st.builds(lambda n, tail: _pdu(bytes([0x10 | n >> 8, n & 0xFF]), tail),
              st.integers(0, 0x3FF), st.binary(max_size=6)),
    st.builds(lambda sn, tail: _pdu(bytes([0x20 | sn]), tail),
              st.integers(0, 15), st.binary(max_size=7)),
    st.builds(lambda fs, bs, stmin, tail: _pdu(bytes([0x30 | fs, bs, stmin]), tail),
              st.integers(0, 15), st.integers(0, 4), st.integers(0, 0xFF), st.binary(max_size=5)),
)
FC = st.builds(lambda fs, bs, stmin: padded(0x30 | fs, bs, stmin),
               st.sampled_from([0, 0, 0, 1, 2, 3]), st.integers(0, 4),
               st.sampled_from([0, 1, 3, 0x7F, 0x80, 0xF1, 0xFA]))
OP = st.one_of(
    st.tuples(st.just("frame"), st.tuples(IDS, DATA)),
    st.tuples(st.just("frame"), st.tuples(st.just(PHYS), FC)),
    # the first ``cut`` frames of a well-formed request (SF or FF + CFs), in one tick
    st.tuples(st.just("request"), st.tuples(st.integers(1, 600), st.integers(0, 90))),
    st.tuples(st.just("send"), st.integers(1, 40)),
)
STEP = st.tuples(OP, st.one_of(st.integers(0, 3), st.integers(0, 150)))  # then ticks


def request_frames(n: int) -> list[bytes]:
    payload = pattern(n, n)
    if n <= 7:
        return [padded(n, *payload)]
    return [ff(n, payload)] + [cf(k + 1, payload[pos:pos + 7])
                               for k, pos in enumerate(range(6, n, 7))]


Script = list[tuple[tuple[str, object], int]]


def run_script(srv: IsoTpServer, script: Script) -> list[list[Frame]]:
    """Each step: frames in (or a ``send``), then ticks; the frames of every tick."""
    out: list[list[Frame]] = []
    for (op, arg), n_ticks in script:
        if op == "frame":
            can_id, data = arg  # type: ignore[misc]
            assert srv.on_frame(can_id, data) == (can_id in (PHYS, FUNC))
        elif op == "request":
            n, cut = arg  # type: ignore[misc]
            for data in request_frames(n)[:cut]:
                srv.on_frame(PHYS, data)
        else:
            srv.send(pattern(arg))  # type: ignore[arg-type]
        for _ in range(n_ticks):
            out.append(srv.tick())
            assert all(i == RESP and len(d) == 8 for i, d in out[-1])
            srv.take_request()
    return out


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(STEP, max_size=60), st.integers(0, 4), st.integers(0, 3))
def test_random_frames_never_raise_are_deterministic_and_the_server_recovers(
        script: Script, block_size: int, stmin_ms: int) -> None:
    srv = server(block_size=block_size, stmin_ms=stmin_ms)
    out = run_script(srv, script)
    assert run_script(server(block_size=block_size, stmin_ms=stmin_ms), script) == out
    srv.tick()
    srv.take_request()
    # recovery: a response in progress ends (sent, or N_Bs), a new request aborts any reception
    for _ in range(N_BS_TICKS + 6 * STMIN_MAX_MS):
        if not srv.tx_busy:
            break
        srv.tick()
    assert not srv.tx_busy
    payload = pattern(30, 6)
    receive(srv, payload)
    assert srv.take_request() == (payload, False)
    assert respond_to(srv, pattern(25)) == pattern(25)
