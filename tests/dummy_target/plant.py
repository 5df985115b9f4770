"""The dummy plant: an integrator ``x' = u`` (mm, mm/s), its position and setpoint sent in Q8."""

from __future__ import annotations

import numpy as np

from canlayer.dbc import BusSpec
from canlayer.timebase import TICK_S
from plant_emulator.faults import Fault
from plant_emulator.quantize import quantize


class DummyBench:
    trace_columns = ("setpoint_mm", "pos_mm", "speed_mm_s")

    def __init__(self, spec: BusSpec, setpoints: np.ndarray, seed: int) -> None:
        self.setpoints = setpoints
        self.x = float(np.random.default_rng(seed).uniform(-1.0, 1.0))
        self.u = 0.0
        self._sensor = spec["DUMMY_SENSOR"].layout
        self._cmd = spec["DUMMY_COMMAND"].layout
        self._k = 0

    def apply_fault(self, fault: Fault, k: int) -> None:
        return None

    def begin_tick(self, k: int) -> None:
        self._k = k

    def tx_values(self, message: str) -> list[int]:
        v = [0] * len(self._sensor.names)
        v[self._sensor.index("Position")] = quantize(self.x, 8, -32768, 32767)
        v[self._sensor.index("Setpoint")] = quantize(float(self.setpoints[self._k]), 8,
                                                     -32768, 32767)
        return v

    def on_rx(self, message: str, values: tuple[int, ...], k: int) -> None:
        self.u = values[self._cmd.index("Speed")] / 256.0

    def integrate(self, k: int, command_timed_out: bool, tr: dict, i: int) -> None:
        if command_timed_out:
            self.u = 0.0
        tr["setpoint_mm"][i] = self.setpoints[k]
        tr["pos_mm"][i] = self.x
        tr["speed_mm_s"][i] = self.u
        self.x += self.u * TICK_S
