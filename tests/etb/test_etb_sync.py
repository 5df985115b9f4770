"""The lockstep handshake is E2E-checked on both sides: the ECU ticks only on an accepted
``BENCH_SYNC``, the plant integrates only after an accepted tick-end frame (``ETB_ACTUATION``)."""

from __future__ import annotations

import threading
import uuid

import can
import numpy as np
import pytest
from ecubench import etb_spec

from canlayer.tester import BusTester
from firmware.etb import ECU
from firmware.node import make_ecu
from hil.run.drivers import run_ecu_lockstep
from plant_emulator.etb import PLANT
from plant_emulator.etb.bench import EtbBench
from plant_emulator.node import PlantNode


def _plant() -> tuple[PlantNode, BusTester]:
    spec = etb_spec()
    setpoints = np.full(100, 20.0)
    node = PlantNode(PLANT, spec, EtbBench(spec, setpoints, 0), setpoints, [], lockstep=True)
    return node, BusTester(spec)


def test_plant_advances_only_on_an_accepted_actuation() -> None:
    node, ecu = _plant()
    good = ecu.frame("ETB_ACTUATION", HBridgeEnable=1, Duty=1000)
    assert node.on_frame(good, 0) is True
    assert (node.bench.enable, node.bench.duty_q15) == (1, 1000)
    replay = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data),
                         is_extended_id=False)
    assert node.on_frame(replay, 1) is False  # repeated counter
    bad = ecu.frame("ETB_ACTUATION", corrupt=True, HBridgeEnable=1, Duty=-30000)
    assert node.on_frame(bad, 1) is False  # bad CRC
    ext = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data),
                      is_extended_id=True)
    assert node.on_frame(ext, 1) is False  # not even the actuation's id
    assert node.on_frame(ecu.frame("ETB_STATUS", EcuState=1), 1) is False  # not the tick end
    assert node.bench.duty_q15 == 1000  # nothing rejected reached the H-bridge
    rep = node.report()
    assert rep["tick_end_rejected"] == 2
    assert (rep["command_rejected_crc"], rep["command_rejected_counter"]) == (1, 1)
    assert node.on_frame(ecu.frame("ETB_ACTUATION", HBridgeEnable=1, Duty=2000), 1) is True
    assert node.bench.duty_q15 == 2000


def test_ecu_lockstep_driver_ticks_only_on_accepted_syncs() -> None:
    """Through the real lockstep driver on a python-can virtual bus: the bad syncs in between
    do not tick the ECU; each good one does (order on the bus is kept, so the actuation of the
    next good sync comes after the bad ones were handled)."""
    spec = etb_spec()
    node = make_ecu(ECU, spec)
    channel = f"sync-{uuid.uuid4().hex}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    bench_bus = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    worker = threading.Thread(target=run_ecu_lockstep,
                              args=(node, ecu_bus, stop, lambda: 0, 1000), daemon=True)
    worker.start()
    tester = BusTester(spec)
    act_id = spec["ETB_ACTUATION"].frame_id

    def actuation() -> can.Message:
        while True:
            msg = bench_bus.recv(timeout=30.0)
            assert msg is not None, "the ECU did not answer"
            if msg.arbitration_id == act_id:
                return msg

    try:
        good = tester.frame("BENCH_SYNC")
        bench_bus.send(good)
        actuation()
        assert node.tick_count == 1
        bench_bus.send(tester.frame("BENCH_SYNC", corrupt=True))
        bench_bus.send(good)  # replayed: it names tick 0 (stale)
        bench_bus.send(tester.frame("BENCH_SYNC", counter=1))  # tick 1's, intact
        actuation()
        assert node.tick_count == 2
        assert node.sync_rejected == 2
    finally:
        stop.set()
        worker.join(timeout=30.0)
        ecu_bus.shutdown()
        bench_bus.shutdown()
    assert not worker.is_alive()


@pytest.mark.parametrize("corrupt", [False, True])
def test_a_rejected_sync_is_not_a_tick_and_is_reported(corrupt: bool) -> None:
    node = make_ecu(ECU, etb_spec())
    tester = BusTester(node.spec)
    first = tester.frame("BENCH_SYNC")
    assert node.on_frame(first) is True
    # the same tick's sync (no tick ran): corrupted, or again (a repeated counter)
    again = tester.frame("BENCH_SYNC", counter=0, corrupt=True) if corrupt else first
    assert node.on_frame(again) is False
    assert node.tick_count == 0  # on_frame never ticks by itself
    rep = node.report()
    assert rep["sync_rejected"] == 1
    assert rep["sync_rejected_crc" if corrupt else "sync_rejected_counter"] == 1
