"""ECU adapter: CAN driver + COM signal packing around the firmware (not part of the tick).

``EcuNode`` owns the executive and the ETB application. ``on_frame`` is the CAN receive
interrupt (decode to raw signals, push into the firmware's RX FIFO), ``tick`` is the 1 ms timer
interrupt followed by COM transmit: the cyclic frames that are due, each protected with its
alive counter and CRC, with ``ETB_ACTUATION`` always last so that a lockstep plant that has it
has every ECU frame of the tick. Only ``firmware.realtime`` (the real-time driver) reads a clock.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import can

from firmware.common.executive import Executive
from firmware.etb.app import DTC_INFO, STATE_NAMES, EtbApp
from firmware.etb.calibration import EtbCal, build_calibration
from hil.frames import EtbFrames, FrameCodec

RX_MESSAGES = ("ETB_SENSORS", "THROTTLE_DEMAND", "PLANT_AUX")
SYNC_ID_NAME = "BENCH_SYNC"


@dataclass
class TxSlot:
    codec: FrameCodec
    period: int
    counter: int = 0
    sent: int = 0


@dataclass
class EcuNode:
    frames: EtbFrames
    cal: EtbCal
    stop_at_tick: int | None = None  # fault ecu-stop@T: the ECU goes silent from this tick
    app: EtbApp = field(init=False)
    executive: Executive = field(init=False)

    def __post_init__(self) -> None:
        layout = {}
        for name in RX_MESSAGES:
            c = self.frames.by_name[name]
            layout[name] = (c.frame_id, c.data_id or 0, c.cycle_time_ms or 1, c.signal_names)
        self.app = EtbApp(self.cal, layout)
        self.executive = Executive(self.app)
        self.app.exec_kick = self.executive.kick
        f = self.frames
        self._sync_id = f.BENCH_SYNC.frame_id
        self._rx_codecs = {f.by_name[n].frame_id: f.by_name[n] for n in RX_MESSAGES}
        self._status = TxSlot(f.ETB_STATUS, f.ETB_STATUS.cycle_time_ms or 10)
        self._status2 = TxSlot(f.ETB_STATUS2, f.ETB_STATUS2.cycle_time_ms or 10)
        self._diag = TxSlot(f.ETB_DIAG, f.ETB_DIAG.cycle_time_ms or 100)
        self._act = TxSlot(f.ETB_ACTUATION, 1)
        self.stopped = False

    @property
    def tick_count(self) -> int:
        return self.executive.tick_count

    def on_frame(self, msg: can.Message) -> bool:
        """Receive one frame; returns True for a lockstep tick trigger (BENCH_SYNC)."""
        fid = msg.arbitration_id
        if fid == self._sync_id:
            return True
        codec = self._rx_codecs.get(fid)
        if codec is not None and len(msg.data) == codec.length:
            data = bytes(msg.data)
            self.app.com.push(fid, data, codec.decode_raw(data))
        return False

    def tick(self) -> list[can.Message]:
        """Run one firmware tick and return the frames to transmit (actuation last)."""
        if self.stop_at_tick is not None and self.executive.tick_count >= self.stop_at_tick:
            self.stopped = True
            return []
        t = self.executive.tick_count
        self.executive.tick()
        a = self.app
        out: list[can.Message] = []
        if t % self._status.period == 0:
            out.append(self._frame(self._status, (0, 0, a.state, a.pos_q8, a.ref_q8, a.duty_q15)))
            out.append(self._frame(self._status2, (0, 0, a.i_ff_q10, a.i_fric_q10, a.dtc.mask)))
        if t % self._diag.period == 0:
            u16 = 0xFFFF
            vals = (0, 0, min(a.com.rejected_crc(), u16), min(a.com.rejected_counter(), u16),
                    min(a.com.timeouts(), u16))
            out.append(self._frame(self._diag, vals))
        out.append(self._frame(self._act, (0, 0, a.hbridge_enable, a.duty_q15)))
        return out

    def _frame(self, slot: TxSlot, values: tuple[int, ...]) -> can.Message:
        data = slot.codec.encode_protected(values, slot.counter)
        slot.counter = (slot.counter + 1) & 0x0F
        slot.sent += 1
        return can.Message(
            arbitration_id=slot.codec.frame_id, data=data, is_extended_id=False
        )

    def report(self) -> dict:
        """What the run's metrics need from the ECU, as JSON-ready values."""
        a = self.app
        dtcs = []
        for bit, rec in sorted(a.dtc.records.items(), key=lambda kv: kv[1].first_tick):
            name, reason, unit = DTC_INFO[bit]
            dtcs.append({"dtc": name, "bit": bit, "first_ms": rec.first_tick, "reason": reason,
                         "freeze_value": rec.freeze_value, "freeze_unit": unit})
        return {
            "ticks": self.executive.tick_count,
            "final_state": STATE_NAMES[a.state],
            "limp_entered_ms": a.limp_tick if a.limp_tick >= 0 else None,
            "dtc_mask": a.dtc.mask,
            "dtcs": dtcs,
            "rejected_crc": a.com.rejected_crc(),
            "rejected_counter": a.com.rejected_counter(),
            "rx_timeouts": a.com.timeouts(),
            "rx_fifo_overruns": a.com.fifo_overruns,
            "task_errors": self.executive.task_errors,
            "watchdog_trips": self.executive.wdg_trips,
            "last_task_error": self.executive.last_error,
            "stopped_by_fault": self.stopped,
        }


def make_ecu(frames: EtbFrames, overrides: Mapping[str, float] | None = None,
             stop_at_tick: int | None = None) -> EcuNode:
    return EcuNode(frames, build_calibration(overrides), stop_at_tick)
