"""The dummy ECU: ``speed = (setpoint - position) >> gain_shift`` (Q8), integer-only."""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.com import ComRx
from canlayer.params import ParamSet, integer
from firmware.common.dtc import DtcMemory
from firmware.common.signals import FwSignal
from firmware.common.states import STATE_INIT, STATE_LIMP, STATE_RUN

DTC_SENSOR_TIMEOUT = 0
DTC_INTERNAL = 1
DTC_INFO = {DTC_SENSOR_TIMEOUT: ("SENSOR_TIMEOUT", "no valid DUMMY_SENSOR frame", "ms"),
            DTC_INTERNAL: ("INTERNAL_ERROR", "a task raised", "-")}
SIGNAL_MAP = {
    ("DUMMY_SENSOR", "Position"): FwSignal("pos_mm_q8", 8),
    ("DUMMY_SENSOR", "Setpoint"): FwSignal("sp_mm_q8", 8),
    ("DUMMY_COMMAND", "EcuState"): FwSignal("ecu_state"),
    ("DUMMY_COMMAND", "Speed"): FwSignal("speed_mm_s_q8", 8),
}
PARAMS = ParamSet((
    integer("gain_shift", "-", 0, 0, 8, "control", "P gain 8 /s * 2**-gain_shift"),
    integer("rx_timeout_periods", "-", 10, 2, 100, "supervision", "sensor timeout, periods"),
))


@dataclass(frozen=True)
class DummyCal:
    gain_shift: int
    rx_timeout_periods: int


def build_calibration(overrides: object = None) -> DummyCal:
    v = PARAMS.resolve(overrides)  # type: ignore[arg-type]
    return DummyCal(int(v["gain_shift"]), int(v["rx_timeout_periods"]))


class DummyApp:
    def __init__(self, cal: DummyCal, com_rx: ComRx) -> None:
        self.cal = cal
        self.com = com_rx
        self.exec_kick = lambda: None
        self._sensor = com_rx["DUMMY_SENSOR"]
        self._i_pos = self._sensor.slot("pos_mm_q8")
        self._i_sp = self._sensor.slot("sp_mm_q8")
        self.dtc = DtcMemory()
        self.ecu_state = STATE_INIT
        self.limp_tick = -1
        self.valid = 0
        self.speed_mm_s_q8 = 0

    def task_1ms(self, tick: int) -> None:
        self.com.process(tick)
        box = self._sensor
        if box.timed_out:
            if box.last_ok_tick >= 0 and self.ecu_state != STATE_LIMP:
                self.dtc.set(DTC_SENSOR_TIMEOUT, tick, tick - box.last_ok_tick)
                self.ecu_state, self.limp_tick = STATE_LIMP, tick
        elif self.ecu_state == STATE_INIT:
            self.valid += 1
            if self.valid >= 5:
                self.ecu_state = STATE_RUN
        if self.ecu_state == STATE_RUN and box.values is not None:
            e = box.values[self._i_sp] - box.values[self._i_pos]
            self.speed_mm_s_q8 = (e << 3) >> self.cal.gain_shift  # 8 /s at shift 0
        else:
            self.speed_mm_s_q8 = 0
        self.exec_kick()

    def task_10ms(self, tick: int) -> None:
        return None

    def task_100ms(self, tick: int) -> None:
        return None

    def fail_safe(self, tick: int, reason: int) -> None:
        self.dtc.set(DTC_INTERNAL, tick, 0)
        self.ecu_state, self.limp_tick = STATE_LIMP, tick
        self.speed_mm_s_q8 = 0
