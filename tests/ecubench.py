"""The ETB ECU on a test bench: a real ``EcuNode`` fed with E2E-protected frames built from the
DBC by ``canlayer.tester.BusTester`` (the one frame-feeding bench of the test suite).

Sensor counts for a position p (%): TPS1 = round(409.5 + 32.76 p), TPS2 = round(3685.5 -
32.76 p) (0.5 V .. 4.5 V of a 12-bit ADC, rounded half up).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import can

from canlayer.dbc import BENCH_DBC, BusSpec, dbc_path
from canlayer.image import DEV_KEY_PATH, load_key
from canlayer.tester import BusTester
from firmware.common.states import STATE_RUN
from firmware.etb import ECU
from firmware.node import EcuNode, make_ecu

VBAT_13V5_Q8 = 13 * 256 + 128


def etb_spec() -> BusSpec:
    return BusSpec([dbc_path("etb.dbc"), dbc_path(BENCH_DBC)])


def tps_counts(p: float) -> tuple[int, int]:
    return math.floor(409.5 + 32.76 * p + 0.5), math.floor(3685.5 - 32.76 * p + 0.5)


class EcuBench:
    """``step(p)`` sends one tick's frames (sensors at ``p`` %, demand, aux every 10 ms) and
    ticks the ECU; ``act(out)`` decodes the actuation frame of that tick."""

    def __init__(self, overrides: Mapping[str, object] | None = None,
                 node: EcuNode | None = None, secoc: bool = False) -> None:
        """``secoc``: the bus and the ECU with SecOC on (the development key, key id 0)."""
        self.spec = etb_spec()
        if secoc:
            self.spec = self.spec.secured(load_key(DEV_KEY_PATH), 0)
            overrides = {**(overrides or {}), "secoc": 1}
        self.node = node if node is not None else make_ecu(ECU, self.spec, overrides)
        self.bus = BusTester(self.spec, self.node.on_frame)

    @property
    def app(self):  # type: ignore[no-untyped-def]
        return self.node.app

    def sensors(self, p: float, tps2_offset: float = 0.0, *, tps1: int | None = None,
                tps2: int | None = None, current_q10: int = 0, counter: int | None = None,
                corrupt: bool = False) -> None:
        c1 = tps_counts(p)[0] if tps1 is None else tps1
        c2 = tps_counts(p + tps2_offset)[1] if tps2 is None else tps2
        self.bus.send("ETB_SENSORS", counter=counter, corrupt=corrupt, Tps1Raw=c1, Tps2Raw=c2,
                      MotorCurrent=current_q10)

    def demand(self, pct: float) -> None:
        self.bus.send("THROTTLE_DEMAND", DemandPct=math.floor(pct * 256 + 0.5))

    def aux(self, vbat_q8: int = VBAT_13V5_Q8) -> None:
        self.bus.send("PLANT_AUX", BatteryVoltage=vbat_q8)

    def step(self, p: float = 30.0, demand: float | None = None, *, sensors: bool = True,
             **kw: object) -> list[can.Message]:
        t = self.node.tick_count
        if sensors:
            self.sensors(p, **kw)  # type: ignore[arg-type]
        self.demand(p if demand is None else demand)
        if t % 10 == 0:
            self.aux()
        return self.node.tick()

    def to_run(self, p: float = 30.0, ticks: int = 30) -> None:
        for _ in range(ticks):
            self.step(p)
        assert self.app.ecu_state == STATE_RUN

    def act(self, out: list[can.Message]) -> dict[str, int]:
        assert out[-1].arbitration_id == self.spec["ETB_ACTUATION"].frame_id
        return self.bus.decode(out[-1])


def winch_spec() -> BusSpec:
    return BusSpec([dbc_path("winch.dbc"), dbc_path(BENCH_DBC)])


class WinchEcuBench:
    """The winch ECU on the same kind of bench: ``step(count, heave_m)`` sends one tick's
    encoder frame (and the heave every 10 ms, the aux every 10 ms) and ticks the ECU;
    ``valve_v(out)`` is the tick's valve voltage (V)."""

    def __init__(self, overrides: Mapping[str, object] | None = None) -> None:
        from firmware.winch import ECU as WINCH_ECU

        self.spec = winch_spec()
        self.node = make_ecu(WINCH_ECU, self.spec, overrides)
        self.bus = BusTester(self.spec, self.node.on_frame)

    @property
    def app(self):  # type: ignore[no-untyped-def]
        return self.node.app

    def step(self, count: int = 0, heave_m: float = 0.0, *, encoder: bool = True,
             heave: bool = True, tension_n: int = 0, **kw: object) -> list[can.Message]:
        t = self.node.tick_count
        if encoder:
            self.bus.send("WINCH_ENCODER", EncoderCount=count, **kw)  # type: ignore[arg-type]
        if t % 10 == 0:
            if heave:
                self.bus.send("WINCH_HEAVE", HeavePosition=math.floor(heave_m * 2048 + 0.5))
            self.bus.send("WINCH_AUX", LineTension=tension_n, PumpPressure=20 * 64)
        return self.node.tick()

    def to_run(self, ticks: int = 30) -> None:
        for _ in range(ticks):
            self.step()
        assert self.app.ecu_state == STATE_RUN

    def valve_v(self, out: list[can.Message]) -> float:
        assert out[-1].arbitration_id == self.spec["WINCH_VALVE"].frame_id
        return self.bus.decode(out[-1])["ValveVoltage"] / 4096
