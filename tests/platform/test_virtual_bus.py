"""canlayer.transport.virtual.VirtualBus: python-can's virtual bus with a cheaper copy per frame.
It must stay python-can's bus to every other client: the same channel, the same frames, the
same fields on each copy, the same errors."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus as PythonCanVirtualBus

from canlayer.transport.virtual import VirtualBus

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
          "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
FRAMES = [
    can.Message(arbitration_id=0x100, data=b"\x01\x02\x03", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF0, data=bytes(8), is_extended_id=True),
    can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x20, is_error_frame=True, is_extended_id=False),
    can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                error_state_indicator=True, is_extended_id=False),
]


@pytest.fixture
def channel() -> Iterator[str]:
    yield f"vt-{uuid.uuid4().hex}"


def fields(msg: can.Message) -> tuple:
    return tuple(getattr(msg, f) for f in FIELDS)


def test_it_is_python_can_s_virtual_bus_on_the_same_channel(channel: str) -> None:
    ours = VirtualBus(channel=channel)
    theirs = can.Bus(interface="virtual", channel=channel)
    try:
        assert isinstance(ours, PythonCanVirtualBus)
        for m in FRAMES:
            ours.send(m)
            theirs.send(m)
        for m in FRAMES:  # each side receives the other's frames, in order
            got_theirs, got_ours = theirs.recv(timeout=5.0), ours.recv(timeout=5.0)
            assert got_theirs is not None and got_ours is not None
            assert fields(got_theirs) == fields(got_ours)
            assert got_theirs.is_rx and got_theirs.channel == channel
            assert got_theirs.data == m.data and got_theirs.data is not m.data  # a copy
        assert ours.recv(timeout=0.0) is None and theirs.recv(timeout=0.0) is None
    finally:
        ours.shutdown()
        theirs.shutdown()


def test_own_messages_timestamps_and_filters_as_python_can(channel: str) -> None:
    ours = VirtualBus(channel=channel, receive_own_messages=True, preserve_timestamps=True,
                      can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    try:
        stamped = can.Message(timestamp=12.5, arbitration_id=0x100, data=b"\x09",
                              is_extended_id=False)
        ours.send(stamped)
        ours.send(FRAMES[1])  # filtered out on receive
        got = ours.recv(timeout=0.0)
        assert got is not None and got.timestamp == 12.5 and not got.is_rx
        assert ours.recv(timeout=0.0) is None
    finally:
        ours.shutdown()


def test_a_full_member_queue_is_a_can_error_and_a_timed_recv_waits(channel: str) -> None:
    full = can.Bus(interface="virtual", channel=channel, rx_queue_size=1)
    ours = VirtualBus(channel=channel)
    try:
        ours.send(FRAMES[0], timeout=0.01)
        with pytest.raises(can.CanOperationError):
            ours.send(FRAMES[0], timeout=0.01)
        later = threading.Timer(0.05, lambda: full.send(FRAMES[1]))
        later.start()
        got = ours.recv(timeout=30.0)  # blocks until the other member sends
        later.join()
        assert got is not None and got.arbitration_id == FRAMES[1].arbitration_id
    finally:
        ours.shutdown()
        full.shutdown()
    with pytest.raises(can.CanOperationError):
        ours.recv(timeout=0.0)


def test_its_state_is_python_can_s_but_for_the_queue(channel: str) -> None:
    """The constructor follows python-can's (it differs only in the queue type), so a
    python-can upgrade that adds state to VirtualBus shows up here."""
    ours = VirtualBus(channel=channel, receive_own_messages=True, preserve_timestamps=True)
    theirs = PythonCanVirtualBus(channel=channel, receive_own_messages=True,
                                 preserve_timestamps=True)
    bounded = VirtualBus(channel=channel, rx_queue_size=3)  # python-can's own bounded queue
    try:
        mine = {k: v for k, v in vars(ours).items() if k != "queue"}
        assert mine == {k: v for k, v in vars(theirs).items() if k != "queue"}
        assert ours.channel is theirs.channel and ours.queue in ours.channel
        assert type(bounded.queue) is type(theirs.queue)
    finally:
        for bus in (ours, theirs, bounded):
            bus.shutdown()
    assert channel not in can.interfaces.virtual.channels  # every member left the registry
