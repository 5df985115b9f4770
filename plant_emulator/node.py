"""Plant adapter: a target's emulated hardware and the rest of the vehicle, on the bus.

:class:`PlantDefinition` is what a target's plant package declares (``plant_emulator/etb``):
the DBC nodes the plant process plays (the throttle body itself and the vehicle around it), the
message the generic frame faults act on, and how to build its *bench* (the model bound to the
frames). :class:`PlantNode` runs it with the shared CAN layer:

* transmit (``canlayer.com.ComTx``): every message of the played nodes, in tick order; in
  lockstep also the bench's ``BENCH_SYNC``, last. Per tick ``k`` the bench samples its sensors
  at ``t = k`` ms and gives each due message its raw values; the fault plan may drop, repeat
  the counter of, or corrupt the sensor frame, or silence the plant;
* receive (``canlayer.com.ComRx``): every message the played nodes receive, E2E-checked like any
  receiver; only accepted frames reach the bench (the actuation) and the trace (the ECU's
  state); the ECU's tick-end frame (``HilTickEnd``, the actuation) is what a lockstep plant
  waits for, and only an accepted one ends the wait (a rejected actuation is no command, so it
  cannot be the tick's command either);
* ``integrate(k)``: the actuation's timeout is supervised (the H-bridge driver's communication
  watchdog: no valid command for ``PLANT_RX_TIMEOUT_PERIODS`` cycles switches it off), the
  trace row ``k`` is recorded and the model integrates ``[k, k+1]``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import can
import numpy as np

from canlayer.com import ComRx, ComTx, RxMessage, TxMessage
from canlayer.dbc import BusSpec, DbcError, SyncTick
from canlayer.e2e import COUNTER_MASK
from canlayer.message import data_frame, fd_frame
from canlayer.params import CalibrationError, ParamSet, Value
from canlayer.rxaudit import ConflictLog
from plant_emulator.faults import Fault, FaultPlan
from plant_emulator.trace import TraceWriter

BENCH_NODE = "BENCH"
PLANT_RX_TIMEOUT_PERIODS = 10  # the ECU's command is stale after 10 of its cycles


class Bench(Protocol):
    """A target's model bound to its frames (see ``plant_emulator/etb/bench.py``)."""

    trace_columns: tuple[str, ...]

    def apply_fault(self, fault: Fault, k: int) -> None: ...
    def begin_tick(self, k: int) -> None: ...
    def tx_values(self, message: str) -> Sequence[int]: ...
    def on_rx(self, message: str, values: tuple[int, ...], k: int) -> None: ...
    def integrate(self, k: int, command_timed_out: bool, tr: dict[str, np.ndarray],
                  i: int) -> None: ...


@dataclass(frozen=True)
class PlantDefinition:
    """Plant side of a target. ``make_bench(spec, setpoints, seed)`` builds its bench; a plant
    that declares its physical parameters (``params``, a ``canlayer.params.ParamSet``: ``hil
    plant-params``, ``hil run --plant FILE``) gets them resolved, as
    ``make_bench(spec, setpoints, seed, plant=values)``. Build it with :meth:`build_bench`."""

    target: str
    nodes: tuple[str, ...]
    dbc_files: tuple[str, ...]
    make_bench: Callable[..., Any]
    fault_kinds: Mapping[str, str | None]
    fault_message: str
    status_state: tuple[str, str]
    params: ParamSet | None = None

    def resolve_plant(self, overrides: Mapping[str, object] | None = None
                      ) -> dict[str, Value] | None:
        """The plant's parameter values: the defaults with ``overrides`` (a plant file's
        values) checked and applied; None for a plant without declared parameters.
        ``CalibrationError`` (one line naming the key) for a bad name, value or combination."""
        if self.params is None:
            if overrides:
                raise CalibrationError(f"target {self.target} declares no plant parameters")
            return None
        return self.params.resolve(overrides)

    def build_bench(self, spec: BusSpec, setpoints: Sequence[float], seed: int,
                    plant: Mapping[str, object] | None = None) -> Bench:
        """The bench, with the plant's parameters resolved from the overrides ``plant``."""
        values = self.resolve_plant(plant)
        if values is None:
            return self.make_bench(spec, setpoints, seed)
        return self.make_bench(spec, setpoints, seed, plant=values)


def _corrupt_position(spec: BusSpec, message: str) -> tuple[int, int]:
    """(byte, mask) of the most significant bit of ``message``'s first payload signal."""
    m = spec[message]
    f = m.layout.fields[m.payload_indices[0]]
    bit = f.shift + f.bits - 1
    return bit // 8, 1 << (bit % 8)


class PlantNode:
    def __init__(self, definition: PlantDefinition, spec: BusSpec, bench: Bench,
                 setpoints: Sequence[float], faults: list[Fault], lockstep: bool,
                 trace_dir: Path | None = None, sync: bool = True, fd: bool = False) -> None:
        """``sync``: in lockstep this node sends the bench's ``BENCH_SYNC`` (one node of a
        :class:`PlantGroup` does, the others not); ``fd``: a CAN FD bus, the node sends FD
        frames (bit-rate switch)."""
        self._make_frame = fd_frame if fd else data_frame
        self.definition = definition
        self.bench = bench
        self.n_ticks = len(setpoints)
        self.lockstep = lockstep
        self.plan = FaultPlan(list(faults))
        played = definition.nodes + ((BENCH_NODE,) if lockstep and sync else ())
        txs = []
        for m in spec.tx_order(played):
            if m.cycle_ticks is None:
                raise DbcError(f"{m.name}: a plant message without GenMsgCycleTime")
            txs.append(TxMessage(m.layout, m.e2e, m.cycle_ticks, None, m.tick_end, m.secoc))
        self.tx = ComTx(txs)
        sync_spec = next((m for m in spec.tx_order(played) if BENCH_NODE in m.senders), None)
        self._sync = next((t for t, m in zip(txs, spec.tx_order(played), strict=True)
                           if BENCH_NODE in m.senders), None)
        self._sync_tick = SyncTick(sync_spec) if sync_spec is not None else None
        rx_specs = spec.received_by(definition.nodes)
        self.rx = ComRx([RxMessage(m.layout, m.e2e,
                                   (m.cycle_ticks or 0) * PLANT_RX_TIMEOUT_PERIODS, None,
                                   m.secoc)
                         for m in rx_specs])
        ends = [m for m in rx_specs if m.tick_end]
        if len(ends) != 1:
            raise DbcError(f"{definition.target}: the plant needs exactly one {'HilTickEnd'} "
                           f"message from the ECU, found {[m.name for m in ends]}")
        self.awaited = ends[0]
        self._awaited_rx = self.rx[self.awaited.name]
        self._fault_tx = self.tx[definition.fault_message]
        self._corrupt = _corrupt_position(spec, definition.fault_message)
        status_msg, status_sig = definition.status_state
        self._status_name = status_msg
        self._i_state = spec[status_msg].layout.index(status_sig)
        self.ecu_state = 0
        self.command_fresh = False
        self.sent = 0
        self.received = 0
        self.tick_end_rejected = 0
        self.last_rx_own = False  # the last received frame is the bench's own traffic
        self._rx_ids = frozenset(self.rx.by_id)
        self.known_ids = frozenset(spec.by_id)
        self._tx_ids = frozenset(m.layout.frame_id for m in txs)
        self.conflicts = ConflictLog(self.rx)  # a second sender on the ECU's ids (report)
        columns = ("t_ms", "ecu_state", "act_fresh") + tuple(bench.trace_columns)
        self.trace = TraceWriter(columns, trace_dir)
        self.ticks_done = 0

    # ------------------------------------------------------------------ transmit
    def _frame(self, m: TxMessage, k: int) -> bytearray | None:
        """The data of message ``m`` in tick ``k``, with the fault plan applied (None: not sent)."""
        if m is self._sync:
            assert self._sync_tick is not None
            # the sync names its tick (counter = low byte): a replayed one is stale to the ECU
            return self.tx.encode(m, self._sync_tick.values(k), counter=k & COUNTER_MASK)
        plan = self.plan
        if plan.stopped_from is not None:  # plan.silent
            return None
        values = self.bench.tx_values(m.layout.name)
        if m is not self._fault_tx:
            return self.tx.encode(m, values)
        if k < plan.drop_until:
            return None
        if plan.repeat_left > 0 or (plan.repeat_every and plan.repeats_at(k)):
            if plan.repeat_left > 0:
                plan.repeat_left -= 1
            assert m.e2e is not None
            return self.tx.encode(m, values, counter=(m.counter - 1) & COUNTER_MASK)
        data = self.tx.encode(m, values)
        if plan.crc_left > 0:
            plan.crc_left -= 1
            byte, mask = self._corrupt
            data[byte] ^= mask
        return data

    def tx_frames(self, k: int) -> list[can.Message]:
        plan = self.plan
        plan.start_tick(k)
        for f in plan.starting:
            self.bench.apply_fault(f, k)
        self.bench.begin_tick(k)
        out: list[can.Message] = []
        for m in self.tx.messages:
            if k % m.period:
                continue
            data = self._frame(m, k)
            if data is not None:
                out.append(self._make_frame(m.layout.frame_id, data))
        self.sent += len(out)
        return out

    # ------------------------------------------------------------------ receive
    def on_frame(self, msg: can.Message, k: int) -> bool:
        """Take one received frame; returns True for an *accepted* tick-end frame of the ECU
        (in lockstep the plant integrates once it has it). A tick-end frame that the E2E check
        rejects returns False and is counted in ``tick_end_rejected``."""
        self.received += 1
        fid = msg.arbitration_id
        m = self.rx.receive(fid, bytes(msg.data), k, msg.is_extended_id, msg.is_remote_frame,
                            msg.is_error_frame)
        self.last_rx_own = m is not None or self._unsupervised(msg)
        if m is not None:
            self._accepted(m, k)
            return m is self._awaited_rx
        if fid == self.awaited.frame_id and not msg.is_extended_id and not msg.is_error_frame:
            self.tick_end_rejected += 1
        if fid in self._rx_ids:
            self.conflicts.poll(k)
        return False

    def _unsupervised(self, msg: can.Message) -> bool:
        """A frame of the bus's other nodes that the plant does not receive (none on the ETB
        bus): nothing checks it here, so it counts as traffic. Frames of the plant's own ids can
        only come from someone else, and every other rejected frame is foreign."""
        fid = msg.arbitration_id
        return (not msg.is_extended_id and not msg.is_remote_frame and not msg.is_error_frame
                and fid in self.known_ids
                and fid not in self._rx_ids and fid not in self._tx_ids)

    def _accepted(self, m: RxMessage, k: int) -> None:
        values = m.values
        assert values is not None
        name = m.layout.name
        if m is self._awaited_rx:
            self.command_fresh = True
        if name == self._status_name:
            self.ecu_state = values[self._i_state]
        self.bench.on_rx(name, values, k)

    # ------------------------------------------------------------------ physics
    def integrate(self, k: int) -> None:
        self.rx.supervise(k)
        w = self.trace
        tr, i = w.buf, w.i
        tr["t_ms"][i] = k
        tr["ecu_state"][i] = self.ecu_state
        tr["act_fresh"][i] = 1.0 if self.command_fresh else 0.0
        self.command_fresh = False
        self.bench.integrate(k, self._awaited_rx.timed_out, tr, i)
        w.commit()
        self.ticks_done = k + 1

    def truncated_trace(self) -> dict[str, np.ndarray]:
        """The trace so far, whole (an in-memory trace: tests and tools)."""
        return self.trace.arrays()

    def report(self) -> dict:
        act = self._awaited_rx.e2e_state
        return {
            "ticks": self.ticks_done,
            "frames_sent": self.sent,
            "frames_received": self.received,
            "command_rejected_crc": act.n_bad_crc,
            "command_rejected_counter": act.n_repeated + act.n_wrong_sequence,
            "command_rejected_mac": self._awaited_rx.secoc_state.n_mac_fail,
            "tick_end_rejected": self.tick_end_rejected,
            "rx_rejected_crc": self.rx.rejected_crc(),
            "rx_rejected_counter": self.rx.rejected_counter(),
            "rx_rejected_mac": self.rx.rejected_mac(),
            "rx_filtered": self.rx.filtered(),
            "rx_filtered_by_kind": {"id": self.rx.filtered_id, "format": self.rx.filtered_format,
                                    "length": self.rx.filtered_length},
            "rx_conflicts": self.rx.conflicts(),
            "rx_resyncs": self.rx.resyncs(),
            "rx_conflict_log": self.conflicts.entries,
        }


class PlantGroup:
    """The plants of several targets on one bus in one process (``hil run etb+winch``): the
    lockstep driver runs it as it runs one :class:`PlantNode`.

    Per tick every member sends its frames, the first member last, with the one ``BENCH_SYNC``
    (it alone is built with ``sync=True``), so every ECU on the bus ticks once on it; every
    received frame goes to every member, whose COM takes its own and filters the others' (a
    plant never acts on another target's actuation); the tick is complete, and the group
    integrates, once every member has its own ECU's accepted tick-end frame.
    """

    def __init__(self, members: Sequence[PlantNode]) -> None:
        if len({m.n_ticks for m in members}) != 1:
            raise ValueError("the plants of a group must run the same number of ticks")
        self.members = tuple(members)
        self.n_ticks = members[0].n_ticks
        self.awaited = _Awaited(" and ".join(m.awaited.name for m in members))
        self.last_rx_own = False
        self._waiting: set[int] = set()
        # the member whose ECU sends each id (its plant receives every frame of its ECU)
        self._owner = {fid: i for i, m in enumerate(members) for fid in m.rx.by_id}

    def tx_frames(self, k: int) -> list[can.Message]:
        out: list[can.Message] = []
        for m in (*self.members[1:], self.members[0]):  # the sync goes last
            out += m.tx_frames(k)
        self._waiting = set(range(len(self.members)))
        return out

    def on_frame(self, msg: can.Message, k: int) -> bool:
        """True once the last member's tick-end frame of tick ``k`` is accepted."""
        own = False
        for i, m in enumerate(self.members):
            if m.on_frame(msg, k):
                self._waiting.discard(i)
            own = own or m.last_rx_own
        self.last_rx_own = own
        return not self._waiting

    def integrate(self, k: int) -> None:
        for m in self.members:
            m.integrate(k)

    def bus_order(self, received: list[tuple[can.Message, int, bool]]
                  ) -> list[tuple[can.Message, int, bool]]:
        """The ECUs' frames of a tick (``(frame, tick, own)``, in the order this process got
        them) in the order a CAN bus carries them: each ECU sends its own in order, and when
        several have a frame pending the lowest identifier wins arbitration. How the ECUs'
        processes happened to be scheduled then never shows in ``frames.log``. Frames of no
        member (foreign) follow, in the order they came."""
        queues: list[list[tuple[can.Message, int, bool]]] = [[] for _ in self.members]
        rest = []
        for item in received:
            owner = self._owner.get(item[0].arbitration_id)
            (rest if owner is None or item[0].is_extended_id else queues[owner]).append(item)
        out = []
        heads = [0] * len(queues)
        while True:
            best = None
            for i, q in enumerate(queues):
                if heads[i] < len(q) and (best is None or q[heads[i]][0].arbitration_id
                                          < queues[best][heads[best]][0].arbitration_id):
                    best = i
            if best is None:
                return out + rest
            out.append(queues[best][heads[best]])
            heads[best] += 1

    @property
    def ticks_done(self) -> int:
        return self.members[0].ticks_done


@dataclass(frozen=True)
class _Awaited:
    name: str
