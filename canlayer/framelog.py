"""candump ``-L`` log of every frame the plant sends or receives (python-can CanutilsLogWriter).

Timestamps. In realtime mode a frame is stamped with the wall clock when it was sent or
received. In lockstep mode wall time means nothing, so frames are stamped on a model bus
timeline: a frame starts no earlier than its tick (``k`` ms) and no earlier than the end of the
previous frame, and occupies its worst-case bit time at the bus bitrate. The log then replays
(``canplayer``, ``python -m can.player``) with the spacing a real 1 Mbit/s bus would have, and
two lockstep runs give identical files.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import can

from canlayer.busload import BusLoadMeter, frame_cost_bits
from canlayer.timebase import TICK_S

BITRATE = 1_000_000


@functools.cache
def _frame_time_s(dlc: int, extended: bool, fd_data_ratio: float | None = None) -> float:
    return frame_cost_bits(dlc, True, extended, fd_data_ratio) / BITRATE


class FrameLog:
    """The log writer and the run's measured bus load (a :class:`BusLoadMeter`, constant
    memory). ``known_ids``: the bus's own 11-bit ids; any other frame (and any error frame) is
    *foreign*: logged as received, counted in ``foreign``, but it neither occupies the modelled
    lockstep timeline nor counts in the measured load (it is not part of the bench's schedule).

    A received frame with a known id is foreign too when the receiver says so (``rx(...,
    own=False)``: the plant passes whether its COM accepted the frame). A third bus member can
    send on the bench's ids; its frames are not the bench's schedule either, so they must not
    move the timestamps of the bench's own frames (the lockstep log of a run with a third
    member then holds the clean run's lines, unchanged, plus the foreign ones) nor raise
    ``bus_load_pct``, which stays the load of the bench's traffic. They are counted in
    ``foreign``. (A genuine frame that the receiver rejected because a foreign one took its
    place counts as foreign, the accepted one as own: the count stays right.)"""

    def __init__(self, path: Path | None, channel: str, lockstep: bool,
                 known_ids: frozenset[int] | None = None,
                 fd_data_bitrate: int | None = None) -> None:
        """``fd_data_bitrate``: a CAN FD bus (bit-rate switch); its FD frames' data phase runs
        at this rate (the timeline and the measured load count them so)."""
        self.lockstep = lockstep
        self.fd_data_ratio = None if fd_data_bitrate is None else fd_data_bitrate / BITRATE
        self.channel = channel
        self.known_ids = known_ids
        self._writer = can.CanutilsLogWriter(str(path), channel=channel) if path else None
        self._fast = not channel.isdigit()  # the writer spells a numeric channel "canN"
        self._t_free_s = 0.0
        self.count = 0
        self.foreign = 0
        self.meter = BusLoadMeter()
        self._costs: dict[tuple[int, bool, bool], tuple[float, float]] = {}
        self._heads: dict[int, str] = {}  # " channel ID#" of the common line, per id

    def _cost(self, dlc: int, extended: bool, fd: bool) -> tuple[float, float]:
        """(bus time s, bits for the meter) of a frame, computed once per kind into ``_costs``
        (a frame the meter cannot count raises as ``frame_bits`` does)."""
        ratio = self.fd_data_ratio if fd else None
        c = self._costs[(dlc, extended, fd)] = (
            _frame_time_s(dlc, extended, ratio),
            frame_cost_bits(dlc, self.meter.worst_case, extended, ratio))
        return c

    def _stamp(self, msg: can.Message, k: int, is_rx: bool, own: bool = True) -> None:
        fid = msg.arbitration_id
        ext = msg.is_extended_id
        err = msg.is_error_frame
        known = self.known_ids
        own = own and (known is None or (fid in known and not ext and not err))
        if self.lockstep:
            t = k * TICK_S
            t_free = self._t_free_s
            if not t > t_free:  # max(t_free, t), the first on a tie, as max() gives it
                t = t_free
            if own:
                kind = (msg.dlc, ext, msg.is_fd)
                cost = self._costs.get(kind) or self._cost(*kind)
                self._t_free_s = t + cost[0]
        else:
            t = msg.timestamp if msg.timestamp else time.time()
        msg.timestamp = t
        msg.is_rx = is_rx
        msg.channel = self.channel
        self.count += 1
        if own:
            if not self.lockstep:
                kind = (msg.dlc, ext, msg.is_fd)
                cost = self._costs.get(kind) or self._cost(*kind)
            self.meter.add_bits(t, cost[1])
        else:
            self.foreign += 1
        w = self._writer
        if w is not None:
            last = w.last_timestamp
            if (not self._fast or ext or err or msg.is_remote_frame or msg.is_fd
                    or last is None or t < last):
                w.on_message_received(msg)
            else:  # the common frame, the line CanutilsLogWriter writes, at a third of its cost
                # (its last_timestamp is the first frame's: it clamps only stamps before that)
                head = self._heads.get(fid)
                if head is None:
                    head = self._heads[fid] = f" {self.channel} {fid:03X}#"
                # "%f" is the f-string's {t:f} (the same C conversion, 6 decimals), cheaper
                w.file.write("(%f)%s%s%s" % (t, head, msg.data.hex().upper(),  # noqa: UP031
                                             " R\n" if is_rx else " T\n"))

    def tx(self, msg: can.Message, k: int) -> None:
        if not self.lockstep:
            msg.timestamp = time.time()
        self._stamp(msg, k, False)

    def rx(self, msg: can.Message, k: int, own: bool = True) -> None:
        """A received frame; ``own`` False: the receiver found it is not the bench's."""
        self._stamp(msg, k, True, own)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.stop()
            self._writer = None
