"""The one table from DBC signals to the firmware variables they carry.

Every scale factor in ``dbc/etb.dbc`` is ``2**-q`` with offset 0, so the raw bus integer *is* the
firmware variable in format Qq: no conversion happens at the bus boundary beyond saturating the
variable into ``[lo_raw, hi_raw]``, the DBC's physical ``[min|max]`` times ``2**q``.
``tests/test_signal_map.py`` checks every entry against the DBC (bit length, signedness, factor,
offset, range) and that the table and the DBC list the same signals.

Integers only: the firmware imports this module.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class FwSignal:
    """Firmware side of one bus signal.

    ``var`` is the firmware variable name (its suffix names the format, see
    ``firmware/common/fixedpoint.py``), ``q`` its fractional bits, ``bits``/``signed`` the bus
    width, ``lo_raw``/``hi_raw`` the range the firmware saturates to before sending and checks
    after receiving.
    """

    var: str
    q: int
    bits: int
    signed: bool
    lo_raw: int
    hi_raw: int


def _u(var: str, bits: int, q: int = 0, hi_raw: int | None = None) -> FwSignal:
    """Unsigned signal over its full width unless the DBC narrows the maximum."""
    return FwSignal(var, q, bits, False, 0, (1 << bits) - 1 if hi_raw is None else hi_raw)


def _s16(var: str, q: int) -> FwSignal:
    """Signed 16-bit signal over its full range (Q15 duty: -1 .. 1 - 2**-15)."""
    return FwSignal(var, q, 16, True, -(1 << 15), (1 << 15) - 1)


# DemandPct is limited to 0..100 % in the DBC: 100 * 2**8 = 25600.
DEMAND_PCT_MAX_Q8 = 100 << 8

SIGNAL_MAP: dict[tuple[str, str], FwSignal] = {
    # BENCH_SYNC (bench -> ECU, lockstep only)
    ("BENCH_SYNC", "SyncCrc"): _u("sync_crc", 8),
    ("BENCH_SYNC", "SyncCounter"): _u("sync_counter", 4),
    ("BENCH_SYNC", "SyncTick"): _u("bench_tick_ms", 16),
    # THROTTLE_DEMAND (vehicle -> ECU)
    ("THROTTLE_DEMAND", "DemandCrc"): _u("demand_crc", 8),
    ("THROTTLE_DEMAND", "DemandCounter"): _u("demand_counter", 4),
    ("THROTTLE_DEMAND", "DemandPct"): _u("demand_pct_q8", 16, 8, DEMAND_PCT_MAX_Q8),
    # ETB_SENSORS (plant -> ECU)
    ("ETB_SENSORS", "SensorsCrc"): _u("sensors_crc", 8),
    ("ETB_SENSORS", "SensorsCounter"): _u("sensors_counter", 4),
    ("ETB_SENSORS", "Tps1Raw"): _u("tps1_adc_raw", 12),
    ("ETB_SENSORS", "Tps2Raw"): _u("tps2_adc_raw", 12),
    ("ETB_SENSORS", "MotorCurrent"): _s16("i_motor_a_q10", 10),
    # ETB_ACTUATION (ECU -> plant)
    ("ETB_ACTUATION", "ActuationCrc"): _u("actuation_crc", 8),
    ("ETB_ACTUATION", "ActuationCounter"): _u("actuation_counter", 4),
    ("ETB_ACTUATION", "HBridgeEnable"): _u("hbridge_enable", 1),
    ("ETB_ACTUATION", "Duty"): _s16("duty_q15", 15),
    # PLANT_AUX (plant -> ECU)
    ("PLANT_AUX", "AuxCrc"): _u("aux_crc", 8),
    ("PLANT_AUX", "AuxCounter"): _u("aux_counter", 4),
    ("PLANT_AUX", "BatteryVoltage"): _u("vbat_v_q8", 16, 8),
    # ETB_STATUS (ECU -> vehicle)
    ("ETB_STATUS", "StatusCrc"): _u("status_crc", 8),
    ("ETB_STATUS", "StatusCounter"): _u("status_counter", 4),
    ("ETB_STATUS", "EcuState"): _u("ecu_state", 3),
    ("ETB_STATUS", "PositionPct"): _s16("pos_pct_q8", 8),
    ("ETB_STATUS", "SetpointPct"): _s16("setpoint_pct_q8", 8),
    ("ETB_STATUS", "DutyCmd"): _s16("duty_q15", 15),
    # ETB_STATUS2 (ECU -> vehicle)
    ("ETB_STATUS2", "Status2Crc"): _u("status2_crc", 8),
    ("ETB_STATUS2", "Status2Counter"): _u("status2_counter", 4),
    ("ETB_STATUS2", "CurrentFeedFwd"): _s16("i_ff_a_q10", 10),
    ("ETB_STATUS2", "CurrentFriction"): _s16("i_fric_a_q10", 10),
    ("ETB_STATUS2", "DtcMask"): _u("dtc_mask", 16),
    # ETB_DIAG (ECU -> vehicle; saturating u16 counts from firmware.common.e2e)
    ("ETB_DIAG", "DiagCrc"): _u("diag_crc", 8),
    ("ETB_DIAG", "DiagCounter"): _u("diag_counter", 4),
    ("ETB_DIAG", "RejectedCrc"): _u("n_rx_bad_crc", 16),
    ("ETB_DIAG", "RejectedCounter"): _u("n_rx_bad_counter", 16),
    ("ETB_DIAG", "RxTimeouts"): _u("n_rx_timeouts", 16),
}


def signals_of(message: str) -> tuple[tuple[str, FwSignal], ...]:
    """``(signal name, FwSignal)`` pairs of one message, in table (= DBC) order."""
    return tuple((sig, fw) for (msg, sig), fw in SIGNAL_MAP.items() if msg == message)
