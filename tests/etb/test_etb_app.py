"""ETB application (firmware/etb/app.py) through a real ECU node fed by the DBC-driven test
bench (``tests/ecubench.py``): state machine, timeouts, plausibility, E2E rejection, TX schedule.
"""

from __future__ import annotations

import can
import pytest
from ecubench import VBAT_13V5_Q8, EcuBench

import firmware.etb.app as etb_app
from canlayer.e2e import COUNTER_MASK, E2E_OK, E2ERxState, e2e_check
from firmware.common.states import STATE_INIT, STATE_LIMP, STATE_RUN
from firmware.etb.app import (
    DTC_AUX_E2E,
    DTC_DEMAND_E2E,
    DTC_INTERNAL,
    DTC_SENSOR_E2E,
    DTC_SENSOR_TIMEOUT,
    DTC_TPS1_RANGE,
    DTC_TPS2_RANGE,
    DTC_TPS_PLAUSIBILITY,
    DTC_WATCHDOG,
)
from firmware.node import error_text


# =========================================================================== application
def test_init_to_run_after_20ms_of_valid_frames() -> None:
    b = EcuBench()
    for t in range(19):
        out = b.step(30.0)
        assert b.app.ecu_state == STATE_INIT, t
        act = b.act(out)
        assert (act["HBridgeEnable"], act["Duty"]) == (0, 0)
    out = b.step(30.0)  # tick 19: 20th valid tick
    assert b.app.ecu_state == STATE_RUN
    assert b.act(out)["HBridgeEnable"] == 1
    assert b.app.dtc.mask == 0
    assert abs(b.app.pos_pct_q8 - 30 * 256) <= 8


def test_init_waits_for_both_sensor_and_demand_frames() -> None:
    b = EcuBench()
    for _ in range(50):
        t = b.node.tick_count
        b.sensors(30.0)
        if t % 10 == 0:
            b.aux(14 * 256)
        b.node.tick()
    assert b.app.ecu_state == STATE_INIT and b.app.dtc.mask == 0


def test_sensor_timeout_limp_exactly_10_ticks_after_last_good_frame() -> None:
    b = EcuBench()
    b.to_run()
    last_good = b.node.tick_count
    b.step(30.0)
    for k in range(1, 10):
        out = b.step(30.0, sensors=False)
        assert b.app.ecu_state == STATE_RUN, k
        assert b.act(out)["HBridgeEnable"] == 1
    out = b.step(30.0, sensors=False)  # last_good + 10
    assert b.app.ecu_state == STATE_LIMP
    assert b.app.limp_tick == last_good + 10
    assert b.app.dtc.is_set(DTC_SENSOR_TIMEOUT)
    rec = b.app.dtc.records[DTC_SENSOR_TIMEOUT]
    assert (rec.first_tick, rec.freeze_value) == (last_good + 10, 10)
    act = b.act(out)
    assert act["Duty"] == 0 and act["HBridgeEnable"] == 0
    assert b.app.dtc.mask == 1 << DTC_SENSOR_TIMEOUT


def test_tps2_offset_sets_plausibility_after_20ms_not_before() -> None:
    b = EcuBench()
    b.to_run()
    onset = b.node.tick_count
    for k in range(20):
        b.step(30.0, tps2_offset=10.0)
        assert not b.app.dtc.is_set(DTC_TPS_PLAUSIBILITY), k
        assert b.app.ecu_state == STATE_RUN, k
    out = b.step(30.0, tps2_offset=10.0)  # 21st disagreeing tick = onset + 20
    assert b.app.dtc.is_set(DTC_TPS_PLAUSIBILITY)
    rec = b.app.dtc.records[DTC_TPS_PLAUSIBILITY]
    assert rec.first_tick == onset + 20
    assert abs(rec.freeze_value + 10 * 256) <= 16  # TPS1 - TPS2 = -10 %
    assert b.app.ecu_state == STATE_LIMP
    assert b.act(out)["Duty"] == 0 and b.act(out)["HBridgeEnable"] == 0


def test_short_disagreement_is_debounced_away() -> None:
    b = EcuBench()
    b.to_run()
    for _ in range(5):
        for _ in range(15):
            b.step(30.0, tps2_offset=10.0)
        b.step(30.0)  # one agreeing tick resets the debounce
    assert b.app.ecu_state == STATE_RUN and b.app.dtc.mask == 0


@pytest.mark.parametrize(
    ("kw", "bit", "freeze"),
    [
        ({"tps1": 150}, DTC_TPS1_RANGE, 150),
        ({"tps1": 4000}, DTC_TPS1_RANGE, 4000),
        ({"tps2": 100}, DTC_TPS2_RANGE, 100),
        ({"tps2": 3950}, DTC_TPS2_RANGE, 3950),
    ],
)
def test_tps_out_of_range_sets_dtc_and_limp(kw: dict[str, int], bit: int, freeze: int) -> None:
    b = EcuBench()
    b.to_run()
    t = b.node.tick_count
    out = b.step(30.0, **kw)  # no debounce on a range fault
    assert b.app.dtc.is_set(bit)
    assert (b.app.dtc.records[bit].first_tick, b.app.dtc.records[bit].freeze_value) == (t, freeze)
    assert b.app.ecu_state == STATE_LIMP
    assert b.act(out)["Duty"] == 0 and b.act(out)["HBridgeEnable"] == 0


def test_tps_out_of_range_in_init_goes_to_limp() -> None:
    b = EcuBench()
    for _ in range(60):
        b.step(30.0, tps1=100)
    assert b.app.ecu_state == STATE_LIMP
    assert b.app.dtc.is_set(DTC_TPS1_RANGE)


def test_bad_crc_and_repeated_counter_are_rejected_before_the_control_code() -> None:
    b = EcuBench()
    b.to_run(30.0)
    com = b.app.com
    assert (com.rejected_crc(), com.rejected_counter()) == (0, 0)
    absurd = 95.0  # a position that would be impossible to miss
    poss = []
    # bad CRC instead of the good frame of this tick (counter not consumed)
    b.sensors(absurd, counter=b.bus.counters["ETB_SENSORS"], corrupt=True)
    b.demand(30.0)
    b.node.tick()
    poss.append(b.app.pos_pct_q8)
    assert com.rejected_crc() == 1
    for _ in range(3):
        b.step(30.0)
        poss.append(b.app.pos_pct_q8)
    # replay: valid CRC but the counter of the last accepted frame
    b.sensors(absurd, counter=(b.bus.counters["ETB_SENSORS"] - 1) & COUNTER_MASK)
    b.demand(30.0)
    b.node.tick()
    poss.append(b.app.pos_pct_q8)
    assert com.rejected_counter() == 1
    for _ in range(3):
        b.step(30.0)
        poss.append(b.app.pos_pct_q8)
    assert all(abs(p - 30 * 256) <= 8 for p in poss), poss
    assert b.app.ecu_state == STATE_RUN and b.app.dtc.mask == 0
    assert (com.rejected_crc(), com.rejected_counter()) == (1, 1)
    # the counts reach ETB_DIAG (100 ms)
    while b.node.tick_count % 100:
        out = b.step(30.0)
    out = b.step(30.0)
    diag = [m for m in out if m.arbitration_id == b.spec["ETB_DIAG"].frame_id]
    assert len(diag) == 1
    d = b.bus.decode(diag[0])
    assert (d["RejectedFrames"], d["RxTimeouts"], d["DtcMask"]) == (2, 0, 0)
    assert not b.app._sensors.invalid and b.app._sensors.err_bucket == 0  # drained again


def test_limp_latches_when_valid_frames_return() -> None:
    b = EcuBench()
    b.to_run()
    for _ in range(12):
        b.step(30.0, sensors=False)
    assert b.app.ecu_state == STATE_LIMP
    for _ in range(200):
        out = b.step(30.0)
        assert b.app.ecu_state == STATE_LIMP
        assert b.act(out)["Duty"] == 0 and b.act(out)["HBridgeEnable"] == 0
    assert abs(b.app.pos_pct_q8 - 30 * 256) <= 8  # measurements still run in LIMP


def test_tx_schedule_status_10ms_diag_100ms_actuation_last() -> None:
    b = EcuBench()
    specs = {b.spec[n].frame_id: b.spec[n] for n in ("ETB_STATUS", "ETB_CONTROL", "ETB_DIAG",
                                                      "ETB_ADAPT", "ETB_ACTUATION")}
    ids = {fid: m.name for fid, m in specs.items()}
    rx = {fid: E2ERxState() for fid in ids}
    states = set()
    for t in range(250):
        out = b.step(30.0 if t < 120 else 50.0)
        names = [ids[m.arbitration_id] for m in out]
        expected = (["ETB_STATUS", "ETB_CONTROL"] if t % 10 == 0 else []) + (
            ["ETB_DIAG", "ETB_ADAPT"] if t % 100 == 0 else []) + ["ETB_ACTUATION"]
        assert names == expected, t
        for m in out:  # every ECU stream is E2E-valid with consecutive counters
            layout = specs[m.arbitration_id].e2e
            assert e2e_check(rx[m.arbitration_id], m.data, layout) == E2E_OK
        if t % 10 == 0:
            st_ = b.bus.decode(out[0])
            assert st_["EcuState"] == b.app.ecu_state
            assert st_["PositionPct"] == b.app.pos_pct_q8
            assert st_["SetpointPct"] == b.app.ref_pct_q8
            states.add(st_["EcuState"])
    assert states == {STATE_INIT, STATE_RUN}


# =========================================================================== fault containment
def test_raising_block_in_run_leads_to_limp_with_internal_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    b = EcuBench()
    for _ in range(40):
        out = b.step(20.0, demand=40.0)
    app = b.node.app
    assert app.ecu_state == STATE_RUN
    assert b.act(out)["HBridgeEnable"] == 1 and app.duty_q15 != 0

    def boom(*args: object) -> int:
        raise ZeroDivisionError("pid exploded")

    monkeypatch.setattr(etb_app, "pid_step", boom)
    t_fail = b.node.tick_count
    out = b.step(20.0, demand=40.0)
    act = b.act(out)
    assert app.ecu_state == STATE_LIMP
    assert app.limp_tick == t_fail
    assert app.dtc.is_set(DTC_INTERNAL)
    assert app.dtc.records[DTC_INTERNAL].first_tick == t_fail
    assert not app.dtc.is_set(DTC_WATCHDOG)
    assert act["Duty"] == 0 and act["HBridgeEnable"] == 0
    assert b.node.executive.task_errors == 1
    assert error_text(b.node.executive) == "ZeroDivisionError: pid exploded"
    # LIMP latches; no further block call, so no further error; outputs stay off
    monkeypatch.undo()
    for _ in range(30):
        act = b.act(b.step(20.0, demand=40.0))
        assert act["Duty"] == 0 and act["HBridgeEnable"] == 0
    assert app.ecu_state == STATE_LIMP
    assert b.node.executive.task_errors == 1 and b.node.executive.wdg_trips == 0


def test_a_value_out_of_range_anywhere_reaches_the_safe_state_never_an_exception() -> None:
    """The receive interrupt drops frames it cannot use; a RAM value COM cannot pack at all (not
    an int) makes the transmit task raise, which the executive turns into LIMP with
    INTERNAL_ERROR; a value beyond its signal's range is clamped on the bus. Nothing escapes."""
    b = EcuBench()
    b.to_run(30.0, ticks=40)
    app = b.app
    for weird in (can.Message(arbitration_id=0x100, data=bytes(64), is_fd=True),
                  can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=7),
                  can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(7)),
                  can.Message(arbitration_id=0x7FF, data=b"")):
        assert b.node.on_frame(weird) is False
    assert b.node.rx.filtered() == 4
    b.step(30.0)
    assert app.ecu_state == STATE_RUN
    # A corrupted RAM value that COM cannot pack (not an int): no state matches it, so the tick
    # switches the outputs off, and transmit raises inside the tick.
    app.ecu_state = None
    while b.node.tick_count % 10:  # to a tick that sends ETB_STATUS (EcuState)
        b.step(30.0)
        app.ecu_state = None
    t = b.node.tick_count
    b.node.tick()
    assert app.ecu_state == STATE_LIMP and app.dtc.is_set(DTC_INTERNAL)
    assert app.dtc.records[DTC_INTERNAL].first_tick == t
    act = b.act(b.step(30.0))
    assert act["HBridgeEnable"] == 0 and act["Duty"] == 0
    app.i_ff_a_q10 = 1 << 20  # an I32 beyond CurrentFeedFwd's 16 bits (LIMP leaves it alone)
    while (ctrl := b.bus.find(b.step(30.0), "ETB_CONTROL")) is None:
        pass
    assert ctrl["CurrentFeedFwd"] == 32767
    assert b.node.tx["ETB_CONTROL"].binding.saturations >= 1


def test_error_frames_are_filtered_even_when_their_class_is_a_control_id() -> None:
    """SocketCAN gives an error frame the id of its error class: CAN_ERR_TRX is 0x010 (the id of
    BENCH_SYNC), CAN_ERR_BUSERROR 0x080 (THROTTLE_DEMAND), CAN_ERR_RESTARTED 0x100
    (ETB_SENSORS). The acceptance filter drops them as it drops remote frames: they neither
    tick the ECU, nor count as a rejected sync, nor reach E2E and the error bucket."""
    b = EcuBench()
    b.to_run(30.0, ticks=40)
    for m in ("BENCH_SYNC", "THROTTLE_DEMAND", "ETB_SENSORS", "PLANT_AUX"):
        spec = b.spec[m]
        for _ in range(20):
            err = can.Message(arbitration_id=spec.frame_id, is_extended_id=False,
                              is_error_frame=True, data=bytes(spec.length))
            assert b.node.on_frame(err) is False
    b.step(30.0)
    rep = b.node.report()
    assert rep["rx_filtered_format"] == 80 and rep["sync_rejected"] == 0
    assert b.app.com.rejected() == 0 and b.node.rx["ETB_SENSORS"].err_bucket == 0
    assert b.app.ecu_state == STATE_RUN and b.app.dtc.mask == 0


# =========================================================================== E2E validity
def _repeat(b: EcuBench, message: str) -> int:
    """The counter of the last frame of ``message`` again (a repeat of it)."""
    return (b.bus.counters[message] - 1) & COUNTER_MASK


def test_every_second_sensor_frame_repeated_gives_sensor_e2e_and_limp_in_28_ms() -> None:
    """The campaign's stream: every second ETB_SENSORS frame repeats the counter. Every other
    frame is good, so the sensor never times out; COM's error bucket makes the message invalid
    at the 15th rejection, 28 ms after the first, and the ECU goes to LIMP with SENSOR_E2E."""
    b = EcuBench()
    b.to_run()
    t0 = b.node.tick_count
    for k in range(60):
        if k % 2 == 0:
            out = b.step(30.0, counter=_repeat(b, "ETB_SENSORS"))
        else:
            out = b.step(30.0)
        if b.app.ecu_state != STATE_RUN:
            break
    assert b.app.ecu_state == STATE_LIMP
    assert b.app.limp_tick == t0 + 28
    assert b.app.dtc.mask == 1 << DTC_SENSOR_E2E  # no timeout: half the frames were good
    rec = b.app.dtc.records[DTC_SENSOR_E2E]
    assert (rec.first_tick, rec.freeze_value) == (t0 + 28, 15)  # 15 frames rejected
    act = b.act(out)
    assert (act["HBridgeEnable"], act["Duty"]) == (0, 0)
    assert b.node.report()["rx_invalidations"] == 1


def test_every_second_demand_frame_repeated_gives_demand_e2e_and_limp() -> None:
    b = EcuBench()
    b.to_run()
    t0 = b.node.tick_count
    for k in range(60):
        b.sensors(30.0)
        if k % 2 == 0:
            b.bus.send("THROTTLE_DEMAND", counter=_repeat(b, "THROTTLE_DEMAND"),
                       DemandPct=30 * 256)
        else:
            b.demand(30.0)
        if b.node.tick_count % 10 == 0:
            b.aux()
        b.node.tick()
    assert b.app.ecu_state == STATE_LIMP and b.app.limp_tick == t0 + 28
    assert b.app.dtc.mask == 1 << DTC_DEMAND_E2E


def test_an_invalid_aux_frame_sets_aux_e2e_only_and_falls_back_to_nominal_battery() -> None:
    """PLANT_AUX (10 ms) with every second frame repeated: invalid at its 29th frame (280 ms),
    a DTC but no LIMP, like its timeout; the battery voltage falls back to 14 V."""
    b = EcuBench()
    b.to_run()
    assert b.app.vbat_v_q8 == VBAT_13V5_Q8
    n_aux = 0
    for _ in range(400):
        t = b.node.tick_count
        b.sensors(30.0)
        b.demand(30.0)
        if t % 10 == 0:
            counter = _repeat(b, "PLANT_AUX") if n_aux % 2 == 0 else None
            b.bus.send("PLANT_AUX", counter=counter, BatteryVoltage=VBAT_13V5_Q8)
            n_aux += 1
        b.node.tick()
        if b.app.dtc.mask:
            break
    assert b.app.dtc.mask == 1 << DTC_AUX_E2E
    assert n_aux == 29
    assert b.app.ecu_state == STATE_RUN
    assert b.app.vbat_v_q8 == etb_app.VBAT_DEFAULT_Q8


def test_a_short_burst_of_bad_frames_leaves_the_ecu_running() -> None:
    b = EcuBench()
    b.to_run()
    for _ in range(6):
        b.step(30.0, counter=_repeat(b, "ETB_SENSORS"))
    for _ in range(20):  # the bucket (18) drains
        b.step(30.0)
    for _ in range(6):
        b.step(30.0, corrupt=True)
    for _ in range(40):
        b.step(30.0)
    assert b.app.ecu_state == STATE_RUN and b.app.dtc.mask == 0
    assert b.app.com.rejected() == 12 and not b.app._sensors.invalid
    # the same two bursts 3 ms apart are one sustained fault: 18 - 3 + 18 >= 30
    for _ in range(6):
        b.step(30.0, counter=_repeat(b, "ETB_SENSORS"))
    for _ in range(3):
        b.step(30.0)
    for _ in range(6):
        b.step(30.0, corrupt=True)
    assert b.app.ecu_state == STATE_LIMP and b.app.dtc.mask == 1 << DTC_SENSOR_E2E


def test_etb_diag_counts_saturate_at_their_signal_widths() -> None:
    b = EcuBench()
    st_ = b.app._sensors.e2e_state
    st_.n_bad_crc = st_.n_repeated = 40000
    b.app._aux.timeouts = 300
    assert (b.app.n_rx_rejected, b.app.n_rx_timeouts) == (0xFFFF, 0xFF)
    out = b.step(30.0)  # tick 0 sends ETB_DIAG
    d = b.bus.find(out, "ETB_DIAG")
    assert d is not None and (d["RejectedFrames"], d["RxTimeouts"]) == (0xFFFF, 0xFF)
    assert b.node.tx["ETB_DIAG"].binding.saturations == 0  # saturated by the app, not COM


# =========================================================================== the lockstep sync
def test_only_an_accepted_bench_sync_ticks_the_ecu() -> None:
    """The lockstep driver ticks the ECU when ``on_frame`` says so: a BENCH_SYNC with a bad CRC,
    a repeated counter or the wrong length does not, and is counted."""
    b = EcuBench()

    def deliver(msg: can.Message) -> None:  # what hil.run.drivers.run_ecu_lockstep does
        if b.node.on_frame(msg):
            b.node.tick()

    sync = b.spec["BENCH_SYNC"]
    good = b.bus.frame("BENCH_SYNC")
    deliver(good)
    assert b.node.tick_count == 1
    deliver(b.bus.frame("BENCH_SYNC", corrupt=True))
    deliver(good)  # a replay of the last sync: it names tick 0 (stale, a counter rejection)
    deliver(can.Message(arbitration_id=sync.frame_id, data=bytes(good.data) + b"\x00",
                        is_extended_id=False))
    deliver(can.Message(arbitration_id=sync.frame_id, is_remote_frame=True, dlc=3,
                        is_extended_id=False))
    assert b.node.tick_count == 1
    rep = b.node.report()
    assert (rep["sync_rejected"], rep["sync_rejected_crc"], rep["sync_rejected_counter"]) == (
        4, 1, 1)
    deliver(b.bus.frame("BENCH_SYNC"))  # names tick 2: one ahead of the ECU, stale too
    assert b.node.tick_count == 1
    deliver(b.bus.frame("BENCH_SYNC", counter=1))  # tick 1's sync intact: in the E2E window
    assert b.node.tick_count == 2
    assert b.app.com.rejected() == 0  # the sync is not one of COM's messages
    assert b.node.report()["sync_rejected_stale"] == 2


def test_a_sync_replayed_from_256_ticks_earlier_is_stale() -> None:
    """The 8-bit counter repeats every 256 ticks and BENCH_SYNC has no other changing content,
    so without the tick byte the sync of tick k - 256 is bit for bit the sync of tick k. It
    names its own tick (``SyncTickHigh``): refused as stale, before the E2E check, so the
    genuine sync after it still ticks the ECU."""
    b = EcuBench()
    syncs = []
    for k in range(260):
        msg = b.bus.frame("BENCH_SYNC", counter=k & 0xFF, SyncTickHigh=k >> 8)
        syncs.append(msg)
        assert b.node.on_frame(msg) is True
        b.node.tick()
    replay = syncs[260 - 256]  # counter 4: the next one's
    assert bytes(replay.data)[2] == 260 & 0xFF
    assert b.node.on_frame(replay) is False
    rep = b.node.report()
    assert (rep["sync_rejected"], rep["sync_rejected_stale"]) == (1, 1)
    assert b.node.sync_e2e.last_counter == 259 & 0xFF  # the E2E state did not move
    assert b.node.on_frame(b.bus.frame("BENCH_SYNC", counter=260 & 0xFF, SyncTickHigh=1))
