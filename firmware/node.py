"""ECU adapter: the CAN driver, COM and the executive around one target's application.

:class:`EcuDefinition` is what a target's firmware package declares (``firmware/etb``): its DBC
node and files, its application class, calibration and signal map, its DTC names. From it and
the bus's DBC, :class:`EcuNode` builds the ECU:

* COM receive for every message the node receives (``canlayer.com.ComRx``; timeouts after
  ``cal.rx_timeout_periods`` cycle times), except the bench's own frames;
* COM transmit for every message it sends, in tick order (``canlayer.com.ComTx``), each value
  bound to the application variable the signal map names and saturated to the DBC range;
* the executive running the application's tasks and then COM transmit;
* with a project key and a UDS channel in the DBCs (``DiagRole``), the diagnostic side
  (``firmware.diag.EcuDiag``): the boot from NVM, and the UDS server, whose frames the receive
  interrupt routes to it and whose tick runs after the executive's (before the tick-end frame).
  In its programming session the executive runs ``tick_held`` (no control, actuator safe); a
  reset it asks for rebuilds the application at the end of the tick from what the boot chose.

``on_frame`` is the CAN receive interrupt (acceptance filter, RX FIFO); it returns True for the
bench's lockstep trigger (``BENCH_SYNC``), and only for one that names the ECU's next tick
(``canlayer.dbc.SyncTick``: a sync replayed from an earlier tick is *stale*, checked before and
without touching the E2E state, so that a replay whose counter happens to be the next one does
not make the genuine sync a repeat) and passes its E2E check (profile 5, like every protected
frame: a sync with a bad CRC, a repeated or out-of-sequence counter or the wrong length does not
tick the ECU). Every refused sync is counted in ``sync_rejected``. ``tick`` is the
1 ms timer interrupt: one executive tick, whose frames it hands to the driver as python-can
messages. Neither reads a clock; only the drivers in ``hil/run/drivers.py`` do.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import can

from canlayer import checked
from canlayer.com import AttrBinding, ComRx, ComTx, RxMessage, TxMessage
from canlayer.dbc import BusSpec, DbcError, MessageSpec, SyncTick
from canlayer.e2e import E2E_OK, E2ERxState, e2e_check
from canlayer.image import register_target
from canlayer.message import data_frame, fd_frame
from canlayer.params import ParamSet
from canlayer.rxaudit import ConflictLog
from canlayer.secoc import SecOcRxState, secoc_verify
from canlayer.timebase import TICK_US
from firmware.common.executive import Executive
from firmware.common.secoc_cal import SECOC_OFF, SecOcCal
from firmware.common.signals import FwSignal
from firmware.common.states import STATE_NAMES
from firmware.diag import EcuDiag

BENCH_NODE = "BENCH"


@dataclass(frozen=True)
class EcuDefinition:
    """Firmware side of a target: everything the platform needs to build and report the ECU.

    ``app_class(cal, com_rx)`` builds the application; it must expose ``ecu_state``,
    ``limp_tick``, ``dtc`` (a ``DtcMemory``), ``exec_kick``, the executive's task methods and
    every variable its signal map names. ``params`` is the calibration's ``ParamSet``;
    ``build_calibration(overrides)`` returns the integer calibration record (with
    ``rx_timeout_periods``); ``dtc_info`` maps a DTC bit to ``(name, reason, freeze unit)``.
    """

    target: str
    node: str
    dbc_files: tuple[str, ...]
    app_class: Callable[..., Any]
    params: ParamSet
    build_calibration: Callable[..., Any]
    signal_map: Mapping[tuple[str, str], FwSignal]
    dtc_info: Mapping[int, tuple[str, str, str]]
    status_state: tuple[str, str] = ("", "EcuState")  # (message, signal) the ECU reports in
    # the ECU id in its calibration images' header (canlayer.image; None: it takes no image);
    # never reused for another target
    image_id: int | None = None

    def __post_init__(self) -> None:
        if self.image_id is not None:
            register_target(self.target, self.image_id)


def error_text(ex: Executive) -> str | None:
    """The executive's last task exception as ``"Type: message"`` (None if there was none)."""
    exc = ex.last_exception
    if exc is None:
        return None
    text = f"{type(exc).__name__}: {exc}"
    return f"fail_safe raised {text}" if ex.last_in_fail_safe else text


def _check_q(m: MessageSpec, signal: str, fw: FwSignal) -> None:
    scale = m.message.get_signal_by_name(signal).scale
    if scale != 2.0 ** -fw.q:
        raise DbcError(f"{m.name}.{signal}: DBC scale {scale} but the signal map says "
                       f"{fw.var} is Q{fw.q} (scale {2.0 ** -fw.q})")


def _mapped(m: MessageSpec, signal_map: Mapping[tuple[str, str], FwSignal]
            ) -> list[tuple[int, FwSignal]]:
    """``(index, FwSignal)`` of every payload signal of ``m``; refuses an unmapped one."""
    out = []
    for i in m.payload_indices:
        name = m.signal_names[i]
        fw = signal_map.get((m.name, name))
        if fw is None:
            raise DbcError(f"{m.name}.{name} has no firmware variable in the signal map")
        _check_q(m, name, fw)
        out.append((i, fw))
    return out


def build_com_rx(spec: BusSpec, node: str, signal_map: Mapping[tuple[str, str], FwSignal],
                 timeout_periods: int) -> ComRx:
    """COM receive of ``node``: every message it receives except the bench's frames."""
    boxes = []
    for m in spec.received_by([node]):
        if BENCH_NODE in m.senders:
            continue
        slots = {fw.var: i for i, fw in _mapped(m, signal_map)}
        timeout = (m.cycle_ticks or 0) * timeout_periods
        boxes.append(RxMessage(m.layout, m.e2e, timeout, slots, m.secoc))
    return ComRx(boxes)


def build_com_tx(spec: BusSpec, node: str, signal_map: Mapping[tuple[str, str], FwSignal],
                 source: object) -> ComTx:
    """COM transmit of ``node``: its messages in tick order, bound to ``source``'s variables."""
    msgs = []
    for m in spec.tx_order([node]):
        entries = []
        for i, fw in _mapped(m, signal_map):
            if not hasattr(source, fw.var):
                raise DbcError(f"{m.name}.{m.signal_names[i]}: the application has no "
                               f"variable {fw.var!r}")
            f = m.layout.fields[i]
            entries.append((i, fw.var, f.lo_raw, f.hi_raw))
        if m.cycle_ticks is None:
            raise DbcError(f"{m.name}: an ECU message without GenMsgCycleTime")
        binding = AttrBinding(source, entries, len(m.signal_names))
        msgs.append(TxMessage(m.layout, m.e2e, m.cycle_ticks, binding, m.tick_end, m.secoc))
    return ComTx(msgs)


@dataclass
class EcuNode:
    definition: EcuDefinition
    spec: BusSpec
    cal: Any
    stop_at_tick: int | None = None  # fault ecu-stop@T: the ECU goes silent from this tick
    hang_at_tick: int | None = None  # fault ecu-hang@T: the firmware task never returns
    fd: bool = False  # a CAN FD bus: the ECU sends FD frames (bit-rate switch), the same data
    nvm_dir: str | None = None  # the ECU's NVM banks (firmware.boot); None: no NVM
    key: bytes | None = None  # the project key (images, seed/key); None: no UDS server
    downgrades: bool = False  # accept an image older than the active one
    app: Any = field(init=False)
    executive: Executive = field(init=False)

    def __post_init__(self) -> None:
        d = self.definition
        self.start_cal = self.cal
        self.diag: EcuDiag | None = None
        if self.key is not None and self._has_uds_channel():
            self.diag = EcuDiag(self, self.spec, self.nvm_dir, self.key, self.downgrades)
        self.programming = False  # UDS programming session: control stopped, actuator safe
        self.reset_pending = False  # UDS 0x11: reboot at the end of this tick
        self.resets = 0
        self.uds_frames_sent = 0
        self.sync_e2e = E2ERxState()  # the lockstep trigger is checked like any protected frame
        self.sync_secoc = SecOcRxState()
        self._boot(tick_count=0)
        self._tick_end_ids = frozenset(m.frame_id for m in self.spec.sent_by([d.node])
                                       if m.tick_end)
        # the UDS channel's request ids: only these frames go to the server (the rest to COM)
        self._uds_ids: frozenset[int] = frozenset()
        if self.diag is not None:
            phys, _resp, func = self.diag.ids
            self._uds_ids = frozenset(i for i in (phys, func) if i is not None)
        self.sync_rejected = 0  # syncs that did not tick the ECU (any reason below)
        self.sync_rejected_filtered = 0  # remote frame or wrong length
        self.sync_rejected_stale = 0  # names another tick than the ECU's next (a replay)
        self.sync_duplicates = 0  # stale ones naming the tick just run (see _sync_ok)
        self.stopped = False
        self.reset_requested = False  # set by the task watchdog: the MCU is being reset
        # the bench's probe of the ECU's RAM (``hil.targets.EcuProbe``): the drivers call it after
        # each tick, outside the tick and its timing, with the tick's cost in ns (None where the
        # tick was not timed); the ECU itself never does
        self.after_tick: Callable[[int | None], None] | None = None

    def _has_uds_channel(self) -> bool:
        """The bus's DBCs give this ECU a UDS channel (a target without one has no server)."""
        try:
            self.spec.diag_ids(self.definition.node)
        except DbcError:
            return False
        return True

    def _boot(self, tick_count: int) -> None:
        """Build the application from the calibration the boot chose (an image from NVM, or
        the one the ECU was started with). A reboot keeps the bench's tick count and the E2E
        alive counters of the frames it sends: the lockstep plant accepts a tick-end frame
        only in sequence (a real ECU restarts its counters, and its receivers resynchronise)."""
        d = self.definition
        old = (self.tx, self.rx) if hasattr(self, "tx") else None
        if self.diag is not None:
            values = self.diag.boot()
            self.cal = d.build_calibration(values) if values is not None else self.start_cal
        self.spec = self._bus(getattr(self.cal, "secoc", SECOC_OFF))
        self.rx = build_com_rx(self.spec, d.node, d.signal_map, self.cal.rx_timeout_periods)
        self.app = d.app_class(self.cal, self.rx)
        self.tx = build_com_tx(self.spec, d.node, d.signal_map, self.app)
        if old is not None:
            # the alive counters, and the SecOC freshness values both ways (a real ECU keeps
            # those in NVM: a freshness value that restarted would make old frames fresh)
            for m, was in zip(self.tx.messages, old[0].messages, strict=True):
                m.counter = was.counter
                m.secoc_tx = was.secoc_tx
            for m in self.rx.by_name.values():
                m.secoc_state = old[1].by_name[m.layout.name].secoc_state
        syncs = [m for m in self.spec.sent_by([BENCH_NODE]) if m.tick_end]
        self._sync = syncs[0] if syncs else None
        self._sync_tick = SyncTick(self._sync) if self._sync is not None else None
        self._sync_id = syncs[0].frame_id if syncs else -1
        self.executive = Executive(self.app, com_tx=self.tx.run)
        self.executive.tick_count = tick_count
        self.app.exec_kick = self.executive.kick
        self.conflicts = ConflictLog(self.rx)  # for the bench, which knows what it sent
        self.programming = False

    def _bus(self, secoc: SecOcCal) -> BusSpec:
        """The bus as the calibration the ECU booted sets it up: with SecOC, the secured frames
        under the key the project key and ``secoc_key_id`` give (boot code)."""
        plain = self.spec.plain
        if not secoc.enabled:
            return plain
        if self.spec.secoc_key_id == secoc.key_id:
            return self.spec  # the bus it was given is secured so already
        if self.key is None:
            raise DbcError(f"{self.definition.target}: the calibration turns SecOC on, but the "
                           "ECU has no project key to derive its key from")
        return plain.secured(self.key, secoc.key_id)

    # ------------------------------------------------------------------ the UDS server's port
    def set_programming(self, on: bool) -> None:
        self.programming = on

    def request_reset(self) -> None:
        self.reset_pending = True

    def set_comm_tx(self, on: bool) -> None:
        """UDS 0x28: the normal messages stop (and their alive counters with them, so that a
        receiver sees no gap when they resume); the tick-end frame, the ECU's actuator output
        in this bench, never does."""
        for m in self.tx.messages:
            m.stopped = not on and not m.tick_end

    def set_dtc_setting(self, on: bool) -> None:
        self.app.dtc.frozen = not on

    def clear_dtcs(self) -> None:
        self.app.dtc.clear()

    @property
    def tick_count(self) -> int:
        return self.executive.tick_count

    def on_frame(self, msg: can.Message) -> bool:
        """Receive interrupt; returns True for an accepted lockstep tick trigger
        (``BENCH_SYNC``)."""
        fid = msg.arbitration_id
        if fid == self._sync_id and not msg.is_extended_id and not msg.is_error_frame:
            return self._sync_ok(msg)
        if (fid in self._uds_ids and self.diag is not None and not msg.is_extended_id
                and not msg.is_remote_frame and not msg.is_error_frame):
            self.diag.server.on_frame(fid, bytes(msg.data))
            return False
        # An error frame's id is its error class (SocketCAN: CAN_ERR_RESTARTED is 0x100, the id
        # of ETB_SENSORS): the acceptance filter drops it like a remote frame.
        self.rx.push(fid, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame,
                     msg.is_error_frame)
        return False

    def skip(self, n: int) -> None:
        """``n`` periods were lost to the host (realtime mode): the tick counter follows the
        clock, so every tick stays plant time."""
        self.executive.skip(n)

    def _sync_ok(self, msg: can.Message) -> bool:
        sync, fresh = self._sync, self._sync_tick
        assert sync is not None and fresh is not None
        data = bytes(msg.data)
        if msg.is_remote_frame or len(data) != sync.length:
            self.sync_rejected += 1
            self.sync_rejected_filtered += 1
            return False
        named = fresh.named(data)
        tick = self.executive.tick_count
        if named != tick & fresh.mask:
            self.sync_rejected += 1
            self.sync_rejected_stale += 1
            if named == (tick - 1) & fresh.mask and sync.secoc is None:
                # A second sync for the tick just run: a copy of the one the ECU ticked on, or
                # the genuine one, if the ECU ticked on a forgery first. The plant never sends
                # one, so it is a second sender either way (the bench's verdict counts it).
                # With SecOC no forgery can have ticked the ECU: a stale sync is only refused.
                self.sync_duplicates += 1
            return False
        assert sync.e2e is not None
        if sync.secoc is not None:
            if not secoc_verify(self.sync_secoc, data, sync.secoc):
                self.sync_rejected += 1
                return False
            data = data[:sync.secoc.auth_length]
        if e2e_check(self.sync_e2e, data, sync.e2e) != E2E_OK:
            self.sync_rejected += 1
            return False
        return True

    def tick(self) -> list[can.Message]:
        """Run one firmware tick and return the frames to transmit (tick-end frame last)."""
        if self.stop_at_tick is not None and self.executive.tick_count >= self.stop_at_tick:
            self.stopped = True
            return []
        if self.hang_at_tick is not None and self.executive.tick_count >= self.hang_at_tick:
            while not self.reset_requested:  # a firmware task stuck in a loop
                pass
            self.stopped = True
            return []
        if self.programming:
            self.executive.tick_held(self.app.programming_hold)
        else:
            self.executive.tick()
        self.conflicts.poll(self.executive.tick_count - 1)
        # a secured bus is CAN FD whatever the ECU was started with (the frames are 16 bytes)
        make = fd_frame if self.fd or self.spec.secoc_key_id is not None else data_frame
        out = [make(fid, data) for fid, data in self.tx.out]
        if self.diag is not None:
            # the UDS channel after the tick's control work (it never delays the 1 ms task);
            # before the tick-end frame, which ends the ECU's tick on the bus
            diag = [data_frame(fid, data) for fid, data in self.diag.server.tick()]
            if diag:
                self.uds_frames_sent += len(diag)
                n_end = sum(1 for fid, _ in self.tx.out if fid in self._tick_end_ids)
                out[len(out) - n_end:len(out) - n_end] = diag
        if self.reset_pending:
            # UDS 0x11, its answer on the bus: the reset ends this tick, so that a request that
            # arrives for the next one reaches the rebooted ECU's server
            self.reset_pending = False
            self.resets += 1
            self._boot(self.executive.tick_count)
        return out

    def report(self) -> dict:
        """What the run's metrics need from the ECU, as JSON-ready values."""
        a = self.app
        us = TICK_US
        dtcs = []
        for bit, rec in sorted(a.dtc.records.items(), key=lambda kv: kv[1].first_tick):
            name, reason, unit = self.definition.dtc_info[bit]
            dtcs.append({"dtc": name, "bit": bit, "first_ms": rec.first_tick * us // 1000,
                         "reason": reason, "freeze_value": rec.freeze_value,
                         "freeze_unit": unit})
        rx = self.rx
        return {
            "ticks": self.executive.tick_count,
            "final_state": STATE_NAMES[a.ecu_state],
            "limp_entered_ms": a.limp_tick * us // 1000 if a.limp_tick >= 0 else None,
            "dtc_mask": a.dtc.mask,
            "dtcs": dtcs,
            "rejected_crc": rx.rejected_crc(),
            "rejected_counter": rx.rejected_counter(),
            "rejected_mac": rx.rejected_mac(),
            "rx_invalidations": rx.invalidations(),
            "rx_timeouts": rx.timeouts(),
            "sync_rejected": self.sync_rejected,
            "sync_rejected_crc": self.sync_e2e.n_bad_crc,
            "sync_rejected_counter": self.sync_e2e.n_repeated + self.sync_e2e.n_wrong_sequence
            + self.sync_rejected_stale,
            "sync_rejected_stale": self.sync_rejected_stale,
            "sync_rejected_filtered": self.sync_rejected_filtered,
            "sync_rejected_mac": self.sync_secoc.n_mac_fail,
            "sync_duplicates": self.sync_duplicates,
            "rx_conflicts": rx.conflicts(),
            "rx_resyncs": rx.resyncs(),
            "rx_conflict_log": self.conflicts.entries,
            "rx_fifo_overruns": rx.fifo_overruns,
            "rx_filtered_id": rx.filtered_id,
            "rx_filtered_format": rx.filtered_format,
            "rx_filtered_length": rx.filtered_length,
            "tx_saturations": sum(m.binding.saturations for m in self.tx.messages
                                  if isinstance(m.binding, AttrBinding)),
            "task_errors": self.executive.task_errors,
            "watchdog_trips": self.executive.wdg_trips,
            "last_task_error": error_text(self.executive),
            "stopped_by_fault": self.stopped,
            "boot": self.diag.info.as_dict() if self.diag is not None else None,
            "resets": self.resets,
            "uds_requests": self.diag.requests if self.diag is not None else 0,
            "uds_negative": self.diag.negative if self.diag is not None else 0,
            "uds_frames_sent": self.uds_frames_sent,
            "width_checked": checked.is_active(),
            "width_violations": [f"{v.site}: {v.what}" for v in checked.violations()[:20]],
        }


def make_ecu(definition: EcuDefinition, spec: BusSpec,
             overrides: Mapping[str, object] | None = None,
             stop_at_tick: int | None = None, hang_at_tick: int | None = None,
             fd: bool = False, nvm_dir: str | None = None, key: bytes | None = None,
             downgrades: bool = False) -> EcuNode:
    return EcuNode(definition, spec, definition.build_calibration(overrides), stop_at_tick,
                   hang_at_tick, fd, nvm_dir, key, downgrades)
