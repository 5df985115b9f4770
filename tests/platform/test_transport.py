"""Tests for the CAN transports: back-to-back on every available python-can interface, plus the
inter-process guarantees of ``unixcan`` (lossless, per-sender order, stale-socket cleanup,
python-can CLI tools) and transport selection.

Timeouts are generous and nothing asserts speed: the suite must pass on a loaded 2-core box.
"""

from __future__ import annotations

import asyncio
import gc
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from canlayer import transport
from canlayer.transport import TRANSPORTS, TransportError, open_bus, resolve_transport
from canlayer.transport.unixcan import UnixCanBus

TIMEOUT = 30.0  # per blocking receive; only reached when something is broken

INTERFACES = [
    "virtual",
    "unixcan",
    pytest.param(
        "socketcan",
        marks=[
            pytest.mark.socketcan,
            pytest.mark.skipif(
                os.environ.get("TEST_SOCKETCAN") != "1", reason="needs vcan0 and TEST_SOCKETCAN=1"
            ),
        ],
    ),
]


@pytest.fixture(autouse=True)
def can_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private unixcan base directory per test, so tests (and a live bench) never collide."""
    base = tmp_path / "c"
    monkeypatch.setenv("HIL_CAN_DIR", str(base))
    return base


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen]]:
    """Child processes started by a test; killed at teardown whatever happened."""
    started: list[subprocess.Popen] = []
    yield started
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=TIMEOUT)


def spawn(procs: list[subprocess.Popen], code: str, *args: str) -> subprocess.Popen:
    """Run ``code`` in a fresh interpreter (same venv, same HIL_CAN_DIR)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    procs.append(proc)
    return proc


def read_line(proc: subprocess.Popen) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    assert line, f"child exited early (rc={proc.poll()})"
    return line


def members(channel_path: Path) -> list[str]:
    return sorted(p.name for p in channel_path.glob("*.sock")) if channel_path.exists() else []


# ----------------------------------------------------------------------------- back-to-back


@pytest.fixture(params=INTERFACES)
def interface(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def make_bus(interface: str) -> Iterator[Callable[..., can.BusABC]]:
    """Factory for buses on one channel of the parametrized interface; all shut down after."""
    channel = "vcan0" if interface == "socketcan" else f"b2b{uuid.uuid4().hex[:8]}"
    buses: list[can.BusABC] = []

    def factory(**kwargs: object) -> can.BusABC:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
        buses.append(bus)
        return bus

    yield factory
    for bus in buses:
        bus.shutdown()


def assert_same_frame(sent: can.Message, got: can.Message | None) -> None:
    assert got is not None, "frame not received"
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.is_remote_frame == sent.is_remote_frame
    assert got.is_fd == sent.is_fd
    assert got.dlc == sent.dlc
    assert bytes(got.data) == bytes(sent.data)
    if sent.is_fd:
        assert got.bitrate_switch == sent.bitrate_switch
        assert got.error_state_indicator == sent.error_state_indicator


def marks_local_frames_rx(bus: can.BusABC) -> bool:
    """python-can's socketcan derives ``is_rx`` from MSG_DONTROUTE, which the kernel sets on
    every frame sent from this host: on a local vcan even another socket's frames arrive with
    ``is_rx=False``. The other transports mark frames from other members as received."""
    return type(bus).__name__ != "SocketcanBus"


class TestBackToBack:
    """The same behaviour on every transport (after python-can's back2back_test.py)."""

    def test_classic_frame(self, make_bus: Callable[..., can.BusABC]) -> None:
        a, b = make_bus(), make_bus()
        msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=[1, 2, 3, 4])
        a.send(msg)
        got = b.recv(TIMEOUT)
        assert_same_frame(msg, got)
        assert got is not None and got.is_rx == marks_local_frames_rx(b)
        assert got.timestamp > 0

    @pytest.mark.parametrize("length", [0, 8, 12, 64])
    def test_fd_frame(self, make_bus: Callable[..., can.BusABC], length: int) -> None:
        a, b = make_bus(fd=True), make_bus(fd=True)
        msg = can.Message(
            arbitration_id=0x18DA00F1,
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(length)),
        )
        a.send(msg)
        assert_same_frame(msg, b.recv(TIMEOUT))

    def test_extended_and_remote(self, make_bus: Callable[..., can.BusABC]) -> None:
        a, b = make_bus(), make_bus()
        frames = [
            can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xaa"),
            can.Message(arbitration_id=0x000, is_extended_id=True, data=b""),
            can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=4),
        ]
        for msg in frames:
            a.send(msg)
        for msg in frames:
            assert_same_frame(msg, b.recv(TIMEOUT))

    def test_receive_own_messages_in_order(self, make_bus: Callable[..., can.BusABC]) -> None:
        a, b = make_bus(receive_own_messages=True), make_bus()
        m1 = can.Message(arbitration_id=0x10, is_extended_id=False, data=b"1")
        x = can.Message(arbitration_id=0x20, is_extended_id=False, data=b"x")
        m2 = can.Message(arbitration_id=0x11, is_extended_id=False, data=b"2")
        a.send(m1)
        b.send(x)
        assert b.recv(TIMEOUT) is not None  # b saw m1
        # x is now queued at a before m2 is sent, so a must see m1, x, m2 in that order
        wait_readable_or_sleep(a)
        a.send(m2)
        got = [a.recv(TIMEOUT) for _ in range(3)]
        assert [g.arbitration_id for g in got if g] == [0x10, 0x20, 0x11]
        assert [g.is_rx for g in got if g] == [False, marks_local_frames_rx(a), False]
        assert b.recv(TIMEOUT) is not None and b.recv(0.05) is None  # m2 only, no echo of x

    def test_no_own_messages_by_default(self, make_bus: Callable[..., can.BusABC]) -> None:
        a, _b = make_bus(), make_bus()
        a.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        assert a.recv(0.1) is None

    def test_broadcast_to_two_receivers(self, make_bus: Callable[..., can.BusABC]) -> None:
        a, b, c = make_bus(), make_bus(), make_bus()
        frames = [
            can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=[i]) for i in range(5)
        ]
        for msg in frames:
            a.send(msg)
        for rx in (b, c):
            for msg in frames:
                assert_same_frame(msg, rx.recv(TIMEOUT))

    def test_software_filters(self, make_bus: Callable[..., can.BusABC]) -> None:
        a = make_bus()
        b = make_bus(can_filters=[{"can_id": 0x200, "can_mask": 0x7F0, "extended": False}])
        for arb_id in (0x100, 0x201, 0x300, 0x20F):
            a.send(can.Message(arbitration_id=arb_id, is_extended_id=False))
        got = [b.recv(TIMEOUT), b.recv(TIMEOUT)]
        assert [g.arbitration_id for g in got if g] == [0x201, 0x20F]
        assert b.recv(0.1) is None

    def test_recv_timeout(self, make_bus: Callable[..., can.BusABC]) -> None:
        a = make_bus()
        assert a.recv(0) is None
        assert a.recv(0.05) is None


def wait_readable_or_sleep(bus: can.BusABC) -> None:
    """Give an in-flight frame time to reach ``bus`` (virtual delivers synchronously)."""
    try:
        fd = bus.fileno()
    except NotImplementedError:
        return
    import select

    select.select([fd], [], [], TIMEOUT)


# ----------------------------------------------------------------------------- unixcan, in process


def test_entry_point_and_channel_layout(can_dir: Path) -> None:
    with can.Bus(interface="unixcan", channel="hil0") as bus:
        assert isinstance(bus, UnixCanBus)
        assert Path(bus.socket_path).parent == can_dir / "hil0"
        assert oct((can_dir / "hil0").stat().st_mode & 0o777) == oct(0o700)
        assert "hil0" in bus.channel_info
        assert bus.protocol == can.CanProtocol.CAN_FD
    assert not (can_dir / "hil0").exists()


def test_absolute_channel_path(tmp_path: Path) -> None:
    path = tmp_path / "abs"
    with UnixCanBus(channel=str(path)) as a, UnixCanBus(channel=str(path)) as b:
        a.send(can.Message(arbitration_id=5, is_extended_id=False))
        assert b.recv(TIMEOUT) is not None
        assert len(members(path)) == 2


def test_shutdown_and_gc_leave_no_socket(can_dir: Path) -> None:
    a, b = UnixCanBus("hil0"), UnixCanBus("hil0")
    path_a, path_b = Path(a.socket_path), Path(b.socket_path)
    assert path_a.exists() and path_b.exists() and path_a != path_b
    a.shutdown()
    a.shutdown()  # idempotent
    assert not path_a.exists() and path_b.exists()
    del b
    gc.collect()
    assert not path_b.exists()
    assert not (can_dir / "hil0").exists()


def test_detect_available_configs() -> None:
    with UnixCanBus("left"), UnixCanBus("right"):
        configs = can.detect_available_configs(interfaces=["unixcan"])
    channels = {c["channel"] for c in configs}
    assert {"left", "right"} <= channels
    assert all(c["interface"] == "unixcan" for c in configs)


def test_uncreatable_channel_is_one_line_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(can.CanInitializationError) as info:
        UnixCanBus(channel=str(blocker / "chan"))
    assert "\n" not in str(info.value) and "cannot create" in str(info.value)
    with pytest.raises(can.CanInitializationError, match="invalid channel"):
        UnixCanBus(channel="a/b")


def test_send_timeout_when_member_does_not_read() -> None:
    with UnixCanBus("hil0") as a, UnixCanBus("hil0"):  # the second member never reads
        msg = can.Message(arbitration_id=1, is_extended_id=False)
        with pytest.raises(can.CanOperationError, match="not reading"):
            for _ in range(100_000):  # the kernel queue holds only a few datagrams
                a.send(msg, timeout=0.01)


def test_a_retried_send_reaches_each_member_once() -> None:
    """A send that times out part-way (one member's queue full) and is retried: the member that
    took the frame the first time does not get it twice (it would see a repeated E2E counter)."""
    with UnixCanBus("hil0") as a, UnixCanBus("hil0") as b, UnixCanBus("hil0") as slow:
        a.send(can.Message(arbitration_id=0, is_extended_id=False), timeout=1.0)
        assert b.recv(1.0) is not None and slow.recv(1.0) is not None
        # the reading member first, so a part-way send has reached it when the slow one blocks
        a._peers = dict(sorted(a._peers.items(), key=lambda kv: kv[0] != b._name))
        got: list[int] = []

        def take() -> None:
            while (m := b.recv(0.0)) is not None:
                got.append(int.from_bytes(m.data, "little"))

        for i in range(1, 100_000):
            msg = can.Message(arbitration_id=1, data=i.to_bytes(4, "little"), is_extended_id=False)
            try:
                a.send(msg, timeout=0.001)  # (timeout=0 would queue it for the slow member)
            except can.CanOperationError:
                assert slow.recv(1.0) is not None  # room for one
                a.send(msg, timeout=1.0)  # the retry
                break
            finally:
                take()
        else:
            pytest.fail("the slow member's queue never filled")
        time.sleep(0.05)
        take()
        assert got == list(range(1, i + 1))


def test_a_non_blocking_send_never_waits_and_a_slow_member_loses_only_its_own_frames() -> None:
    """``send(msg, timeout=0)``: the reading member gets every frame in order; the member that
    does not read gets what its socket took and then the newest MEMBER_QUEUE_FRAMES (the rest is
    its overrun), and is named stalled meanwhile."""
    from canlayer.transport.unixcan import MEMBER_QUEUE_FRAMES

    n = MEMBER_QUEUE_FRAMES + 300
    with UnixCanBus("hil0") as a, UnixCanBus("hil0") as b, UnixCanBus("hil0") as slow:
        got: list[int] = []
        for i in range(n):
            a.send(can.Message(arbitration_id=1, data=i.to_bytes(4, "little"),
                               is_extended_id=False), timeout=0.0)
            while (m := b.recv(0.0)) is not None:
                got.append(int.from_bytes(m.data, "little"))
        time.sleep(0.05)
        while (m := b.recv(0.0)) is not None:
            got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(n))
        assert a.overruns[slow._name] > 0 and a.pending_max == MEMBER_QUEUE_FRAMES
        assert a.stalled_member(0.0) == slow._name and a.flush_tx()
        late: list[int] = []
        while True:
            waiting = a.flush_tx()
            while (m := slow.recv(0.05)) is not None:
                late.append(int.from_bytes(m.data, "little"))
            if not waiting:
                break
        # what its socket took before it filled, then the newest: in order, none twice
        head = next(i for i, x in enumerate(late) if x != i)
        assert late[head:] == list(range(n - len(late) + head, n))
        assert len(late) - head == MEMBER_QUEUE_FRAMES
        assert len(late) + a.overruns[slow._name] == n
        assert a.stalled_member(0.0) is None


def test_mutual_flood_does_not_deadlock() -> None:
    """Both members send before reading; a blocked sender drains its own queue meanwhile."""
    count = 2000
    a, b = UnixCanBus("hil0"), UnixCanBus("hil0")
    results: dict[str, list[int]] = {}

    def flood(bus: UnixCanBus, name: str, arb_id: int) -> None:
        for i in range(count):
            bus.send(can.Message(arbitration_id=arb_id, is_extended_id=False, data=i.to_bytes(4)))
        got = []
        while len(got) < count:
            msg = bus.recv(TIMEOUT)
            if msg is None:
                break
            got.append(int.from_bytes(msg.data))
        results[name] = got

    threads = [
        threading.Thread(target=flood, args=(a, "a", 0x1), daemon=True),
        threading.Thread(target=flood, args=(b, "b", 0x2), daemon=True),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    try:
        assert not any(t.is_alive() for t in threads), "deadlock"
        assert results["a"] == list(range(count)) and results["b"] == list(range(count))
    finally:
        a.shutdown()
        b.shutdown()


def test_asyncio_notifier_uses_fileno() -> None:
    """Own echoes live in a local deque; fileno() must still wake an asyncio Notifier."""

    async def main() -> list[can.Message]:
        with UnixCanBus("hil0", receive_own_messages=True) as bus:
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(bus, [reader], loop=asyncio.get_running_loop())
            try:
                for i in range(3):
                    bus.send(can.Message(arbitration_id=0x40 + i, is_extended_id=False))
                return [await asyncio.wait_for(reader.get_message(), TIMEOUT) for _ in range(3)]
            finally:
                notifier.stop()

    got = asyncio.run(main())
    assert [m.arbitration_id for m in got] == [0x40, 0x41, 0x42]
    assert not any(m.is_rx for m in got)


def _burst(n: int, base: int = 0) -> list[can.Message]:
    return [can.Message(arbitration_id=0x100 + i % 7, data=(base + i).to_bytes(4, "little"),
                        is_extended_id=False) for i in range(n)]


def test_a_burst_reaches_every_member_as_single_frames_in_order() -> None:
    """send_burst: 40 frames (three datagrams of at most MAX_BURST_FRAMES), then a single frame;
    each member's recv() gives the 41 frames one by one, in order; own echoes too."""
    from canlayer.transport.unixcan import MAX_BURST_FRAMES

    assert 40 > 2 * MAX_BURST_FRAMES
    with (UnixCanBus("hil0", receive_own_messages=True) as a, UnixCanBus("hil0") as b,
          UnixCanBus("hil0") as c):
        a.send_burst(_burst(40), timeout=1.0)
        a.send(_burst(1, 40)[0], timeout=1.0)
        for bus in (a, b, c):
            got = [bus.recv(TIMEOUT) for _ in range(41)]
            assert all(m is not None for m in got)
            assert [int.from_bytes(m.data, "little") for m in got] == list(range(41))
            assert [m.arbitration_id for m in got] == [0x100 + i % 7 for i in range(40)] + [0x100]
            assert bus.recv(0.05) is None


def test_an_asyncio_notifier_gets_a_whole_burst() -> None:
    """The rest of a burst waits in the local deque: fileno() must stay readable for it."""

    async def main() -> list[can.Message]:
        with UnixCanBus("hil0") as rx, UnixCanBus("hil0") as tx:
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(rx, [reader], loop=asyncio.get_running_loop())
            try:
                tx.send_burst(_burst(5), timeout=1.0)
                return [await asyncio.wait_for(reader.get_message(), TIMEOUT) for _ in range(5)]
            finally:
                notifier.stop()

    got = asyncio.run(main())
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(5))


def test_a_datagram_that_is_not_whole_records_is_ignored_whole() -> None:
    from canlayer.transport import unixcan

    with UnixCanBus("hil0") as a, UnixCanBus("hil0") as b:
        good = unixcan._encode(_burst(1)[0])
        bad = bytes([0]) + good[1:]  # a wrong magic
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            for junk in (good + bad, good[:-1], good * 2 + b"x", b"\x00" * 7):
                raw.sendto(junk, b.socket_path)
        finally:
            raw.close()
        a.send(_burst(1, 9)[0], timeout=1.0)
        m = b.recv(TIMEOUT)
        assert m is not None and int.from_bytes(m.data, "little") == 9
        assert b.recv(0.05) is None


# ----------------------------------------------------------------------------- unixcan, processes

SENDER = """
    import sys, can
    arb_id, count = int(sys.argv[1], 0), int(sys.argv[2])
    with can.Bus(interface="unixcan", channel="hil0") as bus:
        print("ready", flush=True)
        sys.stdin.readline()
        print("go", flush=True)
        for i in range(count):
            bus.send(can.Message(arbitration_id=arb_id, is_extended_id=False,
                                 data=i.to_bytes(4, "big")))
"""


def receive_sequences(bus: can.BusABC, total: int) -> list[tuple[int, int]]:
    got = []
    for _ in range(total):
        msg = bus.recv(TIMEOUT)
        assert msg is not None, f"lost frames: got {len(got)} of {total}"
        got.append((msg.arbitration_id, int.from_bytes(msg.data, "big")))
    return got


def test_20000_frames_lossless_and_ordered(procs: list[subprocess.Popen]) -> None:
    count = 20_000
    with UnixCanBus("hil0") as rx:
        child = spawn(procs, SENDER, "0x200", str(count))
        assert read_line(child) == "ready"
        child.stdin.write("\n")
        child.stdin.flush()
        got = receive_sequences(rx, count)
        assert rx.recv(0.2) is None
        assert child.wait(TIMEOUT) == 0
    assert got == [(0x200, i) for i in range(count)]


def test_two_senders_interleave_each_ordered(procs: list[subprocess.Popen]) -> None:
    count = 5000
    with UnixCanBus("hil0") as rx:
        children = [spawn(procs, SENDER, hex(arb), str(count)) for arb in (0x301, 0x302)]
        for child in children:
            assert read_line(child) == "ready"
        for child in children:
            child.stdin.write("\n")
            child.stdin.flush()
        for child in children:  # both are sending (and soon blocked) before we read anything
            assert read_line(child) == "go"
        got = receive_sequences(rx, 2 * count)
        for child in children:
            assert child.wait(TIMEOUT) == 0
    for arb in (0x301, 0x302):
        assert [seq for a, seq in got if a == arb] == list(range(count))
    first_done = min(max(i for i, (a, _) in enumerate(got) if a == arb) for arb in (0x301, 0x302))
    assert {a for a, _ in got[:first_done]} == {0x301, 0x302}, "senders did not interleave"


@pytest.mark.parametrize("connected_first", [False, True])
def test_killed_member_socket_is_removed_by_next_send(
    procs: list[subprocess.Popen], can_dir: Path, connected_first: bool
) -> None:
    code = """
        import time, can
        bus = can.Bus(interface="unixcan", channel="hil0")
        print(bus.socket_path, flush=True)
        time.sleep(600)
    """
    with UnixCanBus("hil0") as tx:
        child = spawn(procs, code)
        stale = Path(read_line(child))
        msg = can.Message(arbitration_id=0x5, is_extended_id=False)
        if connected_first:
            tx.send(msg)
        child.send_signal(signal.SIGKILL)
        child.wait(TIMEOUT)
        assert stale.exists(), "SIGKILL cannot clean up; the file must still be there"
        tx.send(msg)
        assert not stale.exists()
        assert members(can_dir / "hil0") == [Path(tx.socket_path).name]


def test_process_exit_without_shutdown_unlinks(
    procs: list[subprocess.Popen], can_dir: Path
) -> None:
    code = """
        import can
        bus = can.Bus(interface="unixcan", channel="hil0")
        print(bus.socket_path, flush=True)
    """
    child = spawn(procs, code)
    path = Path(read_line(child))
    assert child.wait(TIMEOUT) == 0
    assert not path.exists()


def wait_for_members(channel_path: Path, n: int, proc: subprocess.Popen) -> None:
    """Poll until ``n`` members exist (a child joining); fails fast if the child died."""
    import time

    deadline = time.monotonic() + TIMEOUT
    while len(members(channel_path)) < n:
        assert proc.poll() is None, f"child exited with {proc.returncode}"
        assert time.monotonic() < deadline, "child never joined the bus"
        time.sleep(0.02)


def max_dgram_qlen() -> int:
    try:
        return int(Path("/proc/sys/net/unix/max_dgram_qlen").read_text())
    except (OSError, ValueError):
        return 10


def test_can_logger_records_all_frames(
    procs: list[subprocess.Popen], can_dir: Path, tmp_path: Path
) -> None:
    log = tmp_path / "x.log"
    with UnixCanBus("hil0") as tx:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "unixcan", "-c", "hil0", "-f", str(log)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ),
        )
        procs.append(logger)
        wait_for_members(can_dir / "hil0", 2, logger)
        frames = [
            can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=[i, 0xAB])
            for i in range(50)
        ]
        frames.append(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"ext"))
        frames.append(can.Message(arbitration_id=0x77, is_fd=True, data=bytes(range(20))))
        for msg in frames:
            tx.send(msg)
        # Send returns once a frame is queued; the receive queue holds at most max_dgram_qlen
        # datagrams, so after that many fillers every real frame has been read and logged.
        filler = can.Message(arbitration_id=0x7FF, is_extended_id=False)
        for _ in range(max_dgram_qlen() + 5):
            tx.send(filler)
        logger.send_signal(signal.SIGINT)
        _, err = logger.communicate(timeout=TIMEOUT)
        assert logger.returncode == 0, err
    logged = [m for m in can.LogReader(str(log)) if m.arbitration_id != 0x7FF]
    assert len(logged) == len(frames)
    for sent, got in zip(frames, logged, strict=True):
        assert_same_frame(sent, got)
    assert log.read_text().split()[1] == "hil0"  # candump format: (ts) channel id#data


def test_can_player_replays_into_bus(procs: list[subprocess.Popen], tmp_path: Path) -> None:
    log = tmp_path / "replay.log"
    frames = [
        can.Message(
            timestamp=1000.0 + i * 0.001,
            arbitration_id=0x300 + i,
            is_extended_id=False,
            data=[i] * (i + 1),
            channel="hil0",
        )
        for i in range(4)
    ]
    frames.append(
        can.Message(
            timestamp=1000.01,
            arbitration_id=0x12345,
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(16),
            channel="hil0",
        )
    )
    with can.CanutilsLogWriter(str(log)) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    with UnixCanBus("hil0") as rx:
        player = subprocess.run(
            [sys.executable, "-m", "can.player", "-i", "unixcan", "-c", "hil0", str(log)],
            capture_output=True,
            text=True,
            timeout=120,
            env=dict(os.environ),
        )
        assert player.returncode == 0, player.stderr
        for msg in frames:
            assert_same_frame(msg, rx.recv(TIMEOUT))
        assert rx.recv(0.1) is None


# ----------------------------------------------------------------------------- resolve_transport


@pytest.fixture
def no_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Hide the user's python-can configuration: env vars, ~/.canrc, /etc/can.conf, can.rc."""
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/.canrc"])
    monkeypatch.setattr(can, "rc", {})
    return home


def test_transport_names() -> None:
    assert TRANSPORTS == ("auto", "virtual", "unix", "socketcan")
    assert issubclass(TransportError, ValueError)


def test_unknown_transport_lists_valid_names() -> None:
    with pytest.raises(TransportError) as info:
        resolve_transport("carrier-pigeon", None)
    text = str(info.value)
    assert "carrier-pigeon" in text and "\n" not in text
    assert all(name in text for name in TRANSPORTS)


def test_explicit_transports_leave_the_channel_to_the_run() -> None:
    assert resolve_transport("unix", None) == ("unixcan", None, False, None)
    assert resolve_transport("unix", "bus3") == ("unixcan", "bus3", False, None)
    assert resolve_transport("virtual", None) == ("virtual", None, False, None)


@pytest.mark.parametrize("channel", ["a b", "a/b", "", "x" * 65, "-lead", "ch\n"])
def test_bad_channel_names_are_refused(channel: str) -> None:
    with pytest.raises(TransportError) as info:
        resolve_transport("unix", channel)
    assert "\n" not in str(info.value)


@pytest.mark.skipif(transport.socketcan_available(), reason="this kernel has AF_CAN")
def test_socketcan_without_af_can() -> None:
    with pytest.raises(TransportError, match="AF_CAN") as info:
        resolve_transport("socketcan", None)
    assert "\n" not in str(info.value)


def test_socketcan_missing_interface(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(transport, "socketcan_available", lambda: True)
    with pytest.raises(TransportError, match="'vcan9' does not exist"):
        resolve_transport("socketcan", "vcan9")


def test_socketcan_on_a_physical_interface_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(transport, "socketcan_available", lambda: True)
    monkeypatch.setattr(transport, "netdev_exists", lambda name: True)
    monkeypatch.setattr(transport, "is_can_netdev", lambda name: True)
    choice = resolve_transport("socketcan", "can0")
    assert choice.physical and "physical bus socketcan can0" in (choice.note or "")
    assert not resolve_transport("socketcan", "vcan3").physical


def test_socketcan_on_a_network_interface_that_is_not_can() -> None:
    with pytest.raises(TransportError, match="'lo' is a network interface but not a CAN one"):
        resolve_transport("socketcan", "lo")


def test_a_named_adapter_is_physical_and_needs_a_channel() -> None:
    choice = resolve_transport("pcan", "PCAN_USBBUS1")
    assert choice == ("pcan", "PCAN_USBBUS1", True,
                      "transmitting on the physical bus pcan PCAN_USBBUS1")
    with pytest.raises(TransportError, match="needs --channel"):
        resolve_transport("pcan", None)


@pytest.mark.parametrize("name", ["socketcand", "udp" + "_multicast"])
def test_network_interfaces_are_refused(name: str) -> None:
    with pytest.raises(TransportError, match="over the network"):
        resolve_transport(name, "x")
    with pytest.raises(TransportError, match="over the network"):
        open_bus(name, "x")


def test_auto_falls_back_to_unixcan(no_can_config: Path) -> None:
    if transport.socketcan_available() and transport.netdev_exists("vcan0"):
        assert resolve_transport("auto", None)[:2] == ("socketcan", "vcan0")
    else:
        assert resolve_transport("auto", None) == ("unixcan", None, False, None)
        assert resolve_transport("auto", "bus2") == ("unixcan", "bus2", False, None)


def test_auto_uses_a_local_bus_from_the_environment(no_can_config: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envbus")
    assert resolve_transport("auto", None)[:2] == ("virtual", "envbus")
    assert resolve_transport("auto", "cli")[:2] == ("virtual", "cli")


def test_auto_uses_canrc(no_can_config: Path) -> None:
    (no_can_config / ".canrc").write_text("[default]\ninterface = unixcan\nchannel = rcbus\n")
    assert resolve_transport("auto", None)[:2] == ("unixcan", "rcbus")


@pytest.mark.parametrize("config", [
    {"CAN_INTERFACE": "pcan", "CAN_CHANNEL": "PCAN_USBBUS1"},
    {"CAN_INTERFACE": "socketcan", "CAN_CHANNEL": "can0"},
    {"CAN_INTERFACE": "kvaser"},
])
def test_auto_never_picks_a_physical_bus_from_the_configuration(
        no_can_config: Path, monkeypatch: pytest.MonkeyPatch, config: dict[str, str]) -> None:
    for k, v in config.items():
        monkeypatch.setenv(k, v)
    choice = resolve_transport("auto", None)
    assert choice.interface in ("unixcan", "socketcan") and not choice.physical
    assert choice.channel is None or choice.channel.startswith("vcan")
    assert "never uses" in (choice.note or "") and config["CAN_INTERFACE"] in choice.note


def test_auto_never_picks_a_physical_bus_from_canrc(no_can_config: Path) -> None:
    (no_can_config / ".canrc").write_text("[default]\ninterface = pcan\nchannel = PCAN_USBBUS1\n")
    choice = resolve_transport("auto", None)
    assert not choice.physical and choice.interface != "pcan"


def test_a_misspelt_configured_interface_is_refused(no_can_config: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "bogusif")
    with pytest.raises(TransportError, match="unknown interface 'bogusif'"):
        resolve_transport("auto", None)


def test_open_bus_and_errors() -> None:
    with open_bus("unixcan", "hil0", receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert bus.recv(TIMEOUT) is not None
    with pytest.raises(TransportError) as info:
        open_bus("nonexistent-iface", "x")
    assert "\n" not in str(info.value)
    with pytest.raises(TransportError, match="invalid channel"):
        open_bus("unixcan", "a/b")


def test_message_parameter_order_is_python_cans():
    """The per-frame paths build ``can.Message`` by position (``canlayer.message``): the order
    they use must be the installed python-can's, and the frame the one the keywords give."""
    import inspect

    from canlayer.message import MESSAGE_PARAMS, data_frame

    assert tuple(inspect.signature(can.Message.__init__).parameters)[1:] == MESSAGE_PARAMS
    a = data_frame(0x123, bytearray(b"\x01\x02"))
    b = can.Message(arbitration_id=0x123, data=bytearray(b"\x01\x02"), is_extended_id=False)
    assert all(getattr(a, f) == getattr(b, f) for f in MESSAGE_PARAMS if f != "check")
    assert type(a.data) is bytearray and a.dlc == 2 and a.is_rx


def test_a_member_that_ends_hands_its_queued_frames_to_a_slow_reader() -> None:
    """A realtime sender queues frames for a member that does not read yet (``timeout=0``);
    when it shuts down right after its last send, the reader still gets every one of them
    (a logger on a loaded host got a run's frames but its last ticks')."""
    reader = UnixCanBus("slowreader")
    sender = UnixCanBus("slowreader")
    sent = [can.Message(arbitration_id=0x123, data=[i % 256, i // 256], is_extended_id=False)
            for i in range(200)]
    for m in sent:
        sender.send(m, timeout=0.0)  # far more than the reader's socket queue holds
    got: list[bytes] = []

    def read_late() -> None:
        time.sleep(0.05)
        while (m := reader.recv(timeout=0.5)) is not None:
            got.append(bytes(m.data))

    t = threading.Thread(target=read_late)
    t.start()
    sender.shutdown()
    t.join(timeout=10)
    reader.shutdown()
    assert got == [bytes(m.data) for m in sent]
