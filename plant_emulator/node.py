"""Plant adapter: the emulated throttle body and the rest of the vehicle on the bus.

Per tick ``k`` the plant (the bench's time master) samples its sensors at ``t = k ms`` and sends
THROTTLE_DEMAND, ETB_SENSORS, every 10 ms PLANT_AUX and, in lockstep, BENCH_SYNC last. It then
takes the ECU's ETB_ACTUATION (E2E-checked like every receiver) and integrates the interval
``[k, k+1] ms``. Like an H-bridge driver with a communication watchdog it holds the last
accepted command and switches the bridge off when no valid command arrived for 10 ms.

The plant also records the per-tick trace (true position, sensors, current, duty, the ECU's
status) and writes every frame it sends or receives to the candump log.
"""

from __future__ import annotations

from dataclasses import dataclass

import can
import numpy as np

from firmware.common.e2e import E2E_OK, E2ERxState, e2e_check, e2e_reset
from hil.faults import Fault
from hil.frames import EtbFrames
from plant_emulator.etb_model import EtbPlant, tps_counts_to_pct

ACTUATION_TIMEOUT_TICKS = 10  # 10 periods of the 1 ms frame
CORRUPT_BYTE, CORRUPT_MASK = 3, 0x08  # Tps1Raw bit 11: used by mistake it would jump 62 %

TRACE_COLUMNS = (
    "t_ms", "setpoint_pct", "pos_pct", "vel_pct_s", "tps1_raw", "tps2_raw", "tps1_pct",
    "tps2_pct", "i_motor_a", "i_meas_a", "duty", "hbridge", "ecu_state", "ecu_ref_pct",
    "i_ff_a", "i_fric_a", "stuck", "act_fresh",
)


@dataclass
class FaultPlan:
    """Per-tick view of the plant-side faults."""

    faults: list[Fault]
    crc_left: int = 0
    rep_left: int = 0
    drop_until: int = -1
    stopped_from: int | None = None
    tps2_offset_pct: float | None = None  # set on the tick a tps2-offset fault starts

    def start_tick(self, k: int) -> None:
        self.tps2_offset_pct = None
        for f in self.faults:
            if f.at_ms != k:
                continue
            if f.kind == "crc-corrupt":
                self.crc_left += f.count
            elif f.kind == "counter-repeat":
                self.rep_left += f.count
            elif f.kind == "sensor-drop":
                self.drop_until = max(self.drop_until, k + f.count)
            elif f.kind == "plant-stop":
                self.stopped_from = k
            elif f.kind == "tps2-offset":
                self.tps2_offset_pct = float(f.value or 0.0)


class PlantNode:
    def __init__(self, frames: EtbFrames, plant: EtbPlant, setpoints_pct: np.ndarray,
                 faults: list[Fault], lockstep: bool) -> None:
        self.frames = frames
        self.plant = plant
        self.setpoints = np.asarray(setpoints_pct, dtype=np.float64)
        self.n_ticks = len(self.setpoints)
        self.lockstep = lockstep
        self.plan = FaultPlan(list(faults))
        f = frames
        self._act_id = f.ETB_ACTUATION.frame_id
        self._act_data_id = f.ETB_ACTUATION.data_id or 0
        self._status_id = f.ETB_STATUS.frame_id
        self._status2_id = f.ETB_STATUS2.frame_id
        self._counters = {c.name: 0 for c in f}
        self.act_e2e = E2ERxState()
        self.duty_q15 = 0
        self.enable = 0
        self.last_act_tick = -10**9
        self.act_fresh = False
        self.ecu_state = 0
        self.ecu_ref_q8 = 0
        self.i_ff_q10 = 0
        self.i_fric_q10 = 0
        self.sent = 0
        self.received = 0
        self._last_sensors = (0, 0, 0)
        n = self.n_ticks
        self.trace = {c: np.zeros(n, dtype=np.float64) for c in TRACE_COLUMNS}
        self.trace["t_ms"][:] = np.arange(n)
        self.ticks_done = 0

    # ------------------------------------------------------------------ transmit
    def _encode(
        self, name: str, values: tuple[int, ...], counter: int | None = None
    ) -> can.Message:
        codec = self.frames.by_name[name]
        c = self._counters[name] if counter is None else counter
        data = codec.encode_protected(values, c)
        if counter is None:
            self._counters[name] = (c + 1) & 0x0F
        return can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False)

    def tx_frames(self, k: int) -> list[can.Message]:
        plan = self.plan
        plan.start_tick(k)
        if plan.tps2_offset_pct is not None:
            self.plant.tps2_offset_pct = plan.tps2_offset_pct
        sensors = self.plant.sample_sensors()
        self._last_sensors = sensors
        out: list[can.Message] = []
        silent = plan.stopped_from is not None
        if not silent:
            sp_raw = int(round(float(self.setpoints[k]) * 256))
            out.append(self._encode("THROTTLE_DEMAND", (0, 0, min(max(sp_raw, 0), 25600))))
            if k >= plan.drop_until:
                out.append(self._sensor_frame(sensors))
            if k % (self.frames.PLANT_AUX.cycle_time_ms or 10) == 0:
                out.append(self._encode("PLANT_AUX", (0, 0, self.plant.vbat_q8_raw())))
        if self.lockstep:
            out.append(self._encode("BENCH_SYNC", (0, 0, k & 0xFFFF)))
        self.sent += len(out)
        return out

    def _sensor_frame(self, sensors: tuple[int, int, int]) -> can.Message:
        plan = self.plan
        if plan.rep_left > 0:
            # Repeat the previous frame's counter: do not advance the counter.
            plan.rep_left -= 1
            prev = (self._counters["ETB_SENSORS"] - 1) & 0x0F
            return self._encode("ETB_SENSORS", (0, 0, *sensors), counter=prev)
        msg = self._encode("ETB_SENSORS", (0, 0, *sensors))
        if plan.crc_left > 0:
            plan.crc_left -= 1
            msg.data[CORRUPT_BYTE] ^= CORRUPT_MASK
        return msg

    # ------------------------------------------------------------------ receive
    def on_frame(self, msg: can.Message, k: int) -> bool:
        """Take one received frame; returns True for an ETB_ACTUATION frame (accepted or not)."""
        self.received += 1
        fid = msg.arbitration_id
        if fid == self._act_id:
            data = bytes(msg.data)
            if len(data) == 4 and e2e_check(self.act_e2e, data, self._act_data_id) == E2E_OK:
                _, _, en, duty = self.frames.ETB_ACTUATION.decode_raw(data)
                self.enable, self.duty_q15 = en, duty
                self.last_act_tick = k
                self.act_fresh = True
            return True
        if fid == self._status_id and len(msg.data) == 8:
            _, _, st, _pos, ref, _duty = self.frames.ETB_STATUS.decode_raw(bytes(msg.data))
            self.ecu_state, self.ecu_ref_q8 = st, ref
        elif fid == self._status2_id and len(msg.data) == 8:
            _, _, iff, ifr, _dtc = self.frames.ETB_STATUS2.decode_raw(bytes(msg.data))
            self.i_ff_q10, self.i_fric_q10 = iff, ifr
        return False

    # ------------------------------------------------------------------ physics
    def integrate(self, k: int) -> None:
        if k - self.last_act_tick >= ACTUATION_TIMEOUT_TICKS:
            if self.enable or self.duty_q15:
                e2e_reset(self.act_e2e)
            self.enable, self.duty_q15 = 0, 0
        duty = self.duty_q15 / 32768.0
        en = bool(self.enable)
        p = self.plant
        tr = self.trace
        tps1, tps2, i_q10 = self._last_sensors
        # trace row k: state at t = k ms (start of the interval) and the command applied over it
        tr["setpoint_pct"][k] = self.setpoints[k]
        tr["pos_pct"][k] = p.pos_pct
        tr["vel_pct_s"][k] = p.vel_pct_s
        tr["tps1_raw"][k] = tps1
        tr["tps2_raw"][k] = tps2
        tr["tps1_pct"][k] = tps_counts_to_pct(tps1, 1)
        tr["tps2_pct"][k] = tps_counts_to_pct(tps2, 2)
        tr["i_motor_a"][k] = p.i_a
        tr["i_meas_a"][k] = i_q10 / 1024.0
        tr["duty"][k] = duty if en else 0.0
        tr["hbridge"][k] = 1.0 if en else 0.0
        tr["ecu_state"][k] = self.ecu_state
        tr["ecu_ref_pct"][k] = self.ecu_ref_q8 / 256.0
        tr["i_ff_a"][k] = self.i_ff_q10 / 1024.0
        tr["i_fric_a"][k] = self.i_fric_q10 / 1024.0
        tr["stuck"][k] = 1.0 if p.stuck else 0.0
        tr["act_fresh"][k] = 1.0 if self.act_fresh else 0.0
        self.act_fresh = False
        p.step_tick(duty, en)
        self.ticks_done = k + 1

    def truncated_trace(self) -> dict[str, np.ndarray]:
        n = self.ticks_done
        return {c: a[:n].copy() for c, a in self.trace.items()}

    def report(self) -> dict:
        return {
            "ticks": self.ticks_done,
            "frames_sent": self.sent,
            "frames_received": self.received,
            "actuation_rejected_crc": self.act_e2e.n_bad_crc,
            "actuation_rejected_counter": self.act_e2e.n_repeated + self.act_e2e.n_skipped,
        }
