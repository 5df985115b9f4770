"""python-can's ``virtual`` bus, with a cheaper copy per frame.

:class:`VirtualBus` *is* a :class:`can.interfaces.virtual.VirtualBus`: it joins the same
in-process channel registry, with one ``queue.Queue`` per member, so any python-can client
that opens ``can.Bus(interface="virtual", channel=...)`` in the same process is a member of
the same bus and sees the same frames (and sends to it). What differs is the cost, not the
behaviour:

* ``send`` gives each receiving member its own :class:`can.Message` built field by field,
  where python-can's ``copy.deepcopy`` (about 4.6 us a frame on this host) goes through the
  generic copy machinery; the copy has the same fields (its own ``bytearray``, the sender's
  channel id, ``is_rx`` as python-can sets it, the send time as its timestamp unless
  ``preserve_timestamps``);
* a member's receive queue is a ``queue.SimpleQueue`` (put and get in C, no Python lock and
  condition per frame) where python-can's is an unbounded ``queue.Queue``: both take
  python-can's ``put(msg, block=True, timeout=...)`` and ``get(block=True, timeout=...)``, so a
  python-can sender reaches this member as it reaches any other (a bounded ``rx_queue_size``
  keeps python-can's own ``queue.Queue``, which can be full);
* a non-blocking ``recv(timeout=0)`` takes the frame that is there, or returns None at once,
  without ``BusABC.recv``'s clock reads and without raising and catching ``queue.Empty`` (a
  lockstep run receives every frame that way); as ``BusABC.recv(timeout=0)`` it returns None
  when the frame there does not pass the bus's filters.
"""

from __future__ import annotations

import queue
import time
from typing import Any

from can import BusABC, CanOperationError, Message
from can.bus import LOG, CanProtocol
from can.interfaces.virtual import VirtualBus as _PythonCanVirtualBus
from can.interfaces.virtual import channels, channels_lock

__all__ = ["VirtualBus"]


class VirtualBus(_PythonCanVirtualBus):
    def __init__(self, channel: Any = "channel-0", receive_own_messages: bool = False,
                 rx_queue_size: int = 0, preserve_timestamps: bool = False,
                 protocol: CanProtocol = CanProtocol.CAN_20, **kwargs: Any) -> None:
        if rx_queue_size:
            super().__init__(channel, receive_own_messages, rx_queue_size, preserve_timestamps,
                             protocol, **kwargs)
            return
        # python-can's VirtualBus.__init__ (4.x), with an unbounded SimpleQueue as the queue
        BusABC.__init__(self, channel=channel, receive_own_messages=receive_own_messages,
                        **kwargs)
        self.channel_id = channel
        self._can_protocol = protocol
        self.channel_info = f"Virtual bus channel {self.channel_id}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self._open = True
        with channels_lock:
            if self.channel_id not in channels:
                channels[self.channel_id] = []
            self.channel = channels[self.channel_id]
            self.queue = queue.SimpleQueue()  # type: ignore[assignment]
            self.channel.append(self.queue)

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own = self.queue
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            # by position (canlayer.message.MESSAGE_PARAMS): half the cost of by keyword
            copy = Message(timestamp, msg.arbitration_id, msg.is_extended_id,
                           msg.is_remote_frame, msg.is_error_frame, self.channel_id, msg.dlc,
                           bytearray(msg.data), msg.is_fd, bus_queue is not own,
                           msg.bitrate_switch, msg.error_state_indicator)
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise CanOperationError("Could not send message to one or more recipients")

    def recv(self, timeout: float | None = None) -> Message | None:
        if timeout is None or timeout > 0:
            return super().recv(timeout)
        self._check_if_open()
        q = self.queue
        if q.empty():
            return None
        try:
            msg = q.get_nowait()
        except queue.Empty:  # another thread read this member's queue meanwhile
            return None
        if self._filters is None or self._matches_filters(msg):
            LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
            return msg
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if timeout is not None and timeout <= 0:
            self._check_if_open()
            if self.queue.empty():  # empty now; a frame put meanwhile is read next time
                return None, False
            try:
                return self.queue.get_nowait(), False
            except queue.Empty:  # another thread read this member's queue meanwhile
                return None, False
        return super()._recv_internal(timeout)
