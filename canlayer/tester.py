"""Play the rest of a bus from its DBC: frames by message and signal name, counters and CRCs
kept per message (the idea of ``cantools.tester.Tester``, on our raw-integer codec).

    tester = BusTester(spec, deliver=node.on_frame)
    tester.send("ETB_SENSORS", Tps1Raw=1392, Tps2Raw=2703, MotorCurrent=0)
    tester.send("ETB_SENSORS", counter=3, corrupt=True, Tps1Raw=...)   # a bad frame on purpose

Unnamed signals are 0; E2E-protected messages get their own alive counter (advanced per frame
unless ``counter`` is given) and CRC; on a secured bus (``BusSpec.secured``) authenticated ones
their own freshness value (advanced per frame) and MAC, in a CAN FD frame. Offline helper for
tests, tools and the flash tester.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from canlayer.dbc import BusSpec, DbcError
from canlayer.e2e import COUNTER_MASK


class BusTester:
    def __init__(self, spec: BusSpec, deliver: Callable[[can.Message], object] | None = None):
        self.spec = spec
        self.deliver = deliver
        self.counters: dict[str, int] = {}
        self.fvs: dict[str, int] = {}  # SecOC: the last freshness value sent, per message
        self.sent: dict[str, int] = {}

    def frame(self, message: str, *, counter: int | None = None, corrupt: bool = False,
              **signals: int) -> can.Message:
        """The frame ``message`` with raw ``signals``; ``corrupt`` flips bits of the CRC."""
        m = self.spec[message]
        values = [0] * len(m.signal_names)
        for name, value in signals.items():
            try:
                values[m.layout.index(name)] = int(value)
            except KeyError as exc:
                raise DbcError(str(exc.args[0])) from None
        if m.e2e is not None and counter is None:
            counter = self.counters.get(message, 0)
            self.counters[message] = (counter + 1) & COUNTER_MASK
        fv = None
        if m.secoc is not None:
            fv = self.fvs[message] = self.fvs.get(message, 0) + 1
        data = m.encode(values, counter, fv)
        if corrupt:
            data[0] ^= 0x5A
        self.sent[message] = self.sent.get(message, 0) + 1
        return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False,
                           is_fd=len(data) > 8)

    def send(self, message: str, **kw: int) -> can.Message:
        """Build :meth:`frame` and hand it to ``deliver`` (the node's receive interrupt)."""
        msg = self.frame(message, **kw)  # type: ignore[arg-type]
        if self.deliver is not None:
            self.deliver(msg)
        return msg

    def decode(self, msg: can.Message) -> dict[str, int]:
        """Raw signal values of a frame on this bus, by signal name."""
        m = self.spec.by_id.get(msg.arbitration_id)
        if m is None:
            raise DbcError(f"no message with id 0x{msg.arbitration_id:X} on this bus")
        return m.decode(bytes(msg.data))

    def find(self, frames: list[can.Message], message: str) -> dict[str, int] | None:
        """Decoded values of the last frame of ``message`` among ``frames`` (None if absent)."""
        fid = self.spec[message].frame_id
        for msg in reversed(frames):
            if msg.arbitration_id == fid:
                return self.decode(msg)
        return None
