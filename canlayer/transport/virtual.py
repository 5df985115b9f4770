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
* a non-blocking ``recv(timeout=0)`` on an empty queue returns at once instead of raising and
  catching ``queue.Empty`` (a lockstep run polls its bus that way once per tick and node).
"""

from __future__ import annotations

import queue
import time

from can import CanOperationError, Message
from can.interfaces.virtual import VirtualBus as _PythonCanVirtualBus

__all__ = ["VirtualBus"]


class VirtualBus(_PythonCanVirtualBus):
    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own = self.queue
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = Message(timestamp=timestamp, arbitration_id=msg.arbitration_id,
                           is_extended_id=msg.is_extended_id,
                           is_remote_frame=msg.is_remote_frame,
                           is_error_frame=msg.is_error_frame, channel=self.channel_id,
                           dlc=msg.dlc, data=bytearray(msg.data), is_fd=msg.is_fd,
                           is_rx=bus_queue is not own, bitrate_switch=msg.bitrate_switch,
                           error_state_indicator=msg.error_state_indicator)
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise CanOperationError("Could not send message to one or more recipients")

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if timeout is not None and timeout <= 0:
            self._check_if_open()
            if not self.queue.queue:  # empty now; a frame put meanwhile is read next time
                return None, False
            try:
                return self.queue.get_nowait(), False
            except queue.Empty:  # another thread read this member's queue meanwhile
                return None, False
        return super()._recv_internal(timeout)
