"""Receive side of the ECU's COM stack: a CAN RX FIFO, E2E checks and timeouts.

The adapter pushes every received frame (id, payload, raw signal tuple) into the FIFO between
ticks, as a CAN controller fills its receive FIFO. At the start of the base task
``ComRx.process`` takes the frames in arrival order, checks each with the E2E receiver
(``firmware.common.e2e``) and only then copies its signals into the message's mailbox: a
rejected frame never reaches the control code. A message whose last accepted frame is
``timeout_ticks`` or more ticks old is timed out (its mailbox is stale), and its E2E state is
reset so that the sender can resume with any counter.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from firmware.common.e2e import E2E_OK, E2ERxState, e2e_check, e2e_reset

RX_FIFO_DEPTH = 64  # frames; a deeper backlog than this means the tick is starved anyway


@dataclass(slots=True)
class RxMailbox:
    frame_id: int
    data_id: int
    timeout_ticks: int
    e2e: E2ERxState = field(default_factory=E2ERxState)
    values: tuple[int, ...] | None = None
    last_ok_tick: int = -1
    timed_out: bool = True
    timeouts: int = 0
    fresh: bool = False  # an accepted frame arrived in this tick


class ComRx:
    def __init__(self, mailboxes: list[RxMailbox]) -> None:
        self.boxes = {b.frame_id: b for b in mailboxes}
        self.fifo: deque[tuple[int, bytes, tuple[int, ...]]] = deque()
        self.fifo_overruns = 0

    def push(self, frame_id: int, data: bytes, raw: tuple[int, ...]) -> None:
        """Adapter side: queue one received frame (frames for other nodes are ignored)."""
        if frame_id not in self.boxes:
            return
        if len(self.fifo) >= RX_FIFO_DEPTH:
            self.fifo.popleft()
            self.fifo_overruns += 1
        self.fifo.append((frame_id, data, raw))

    def process(self, tick: int) -> None:
        boxes = self.boxes
        for b in boxes.values():
            b.fresh = False
        fifo = self.fifo
        while fifo:
            frame_id, data, raw = fifo.popleft()
            b = boxes[frame_id]
            if e2e_check(b.e2e, data, b.data_id) == E2E_OK:
                b.values = raw
                b.last_ok_tick = tick
                b.timed_out = False
                b.fresh = True
        for b in boxes.values():
            if not b.timed_out and tick - b.last_ok_tick >= b.timeout_ticks:
                b.timed_out = True
                b.timeouts += 1
                e2e_reset(b.e2e)

    def rejected_crc(self) -> int:
        return sum(b.e2e.n_bad_crc for b in self.boxes.values())

    def rejected_counter(self) -> int:
        return sum(b.e2e.n_repeated + b.e2e.n_skipped for b in self.boxes.values())

    def timeouts(self) -> int:
        return sum(b.timeouts for b in self.boxes.values())
