"""The ETB's signal map: which firmware variable each DBC signal carries, in which Q format.

This table is what the ECU's COM uses (``firmware.node.EcuNode`` builds from it):

* receive: the application reads a received signal by its variable name
  (``com_rx["ETB_SENSORS"].slot("tps1_adc_raw")``);
* transmit: each transmitted signal's value is read from the application variable of that name
  and saturated to the DBC's ``[min|max]`` (``canlayer.com.AttrBinding``).

``q`` is the variable's format: the DBC's scale factor must be ``2**-q`` with offset 0, so the raw
bus integer *is* the variable (checked when the node is built, and by
``tests/etb/test_etb_signal_map.py``). Bit width, sign and range come from the DBC only. The E2E
fields (typed ``E2E_Role`` in the DBC) are COM's business and not listed.
"""

from __future__ import annotations

from firmware.common.signals import FwSignal

SIGNAL_MAP: dict[tuple[str, str], FwSignal] = {
    # received (vehicle / plant -> ECU)
    ("THROTTLE_DEMAND", "DemandPct"): FwSignal("demand_pct_q8", 8),
    ("ETB_SENSORS", "Tps1Raw"): FwSignal("tps1_adc_raw"),
    ("ETB_SENSORS", "Tps2Raw"): FwSignal("tps2_adc_raw"),
    ("ETB_SENSORS", "MotorCurrent"): FwSignal("i_motor_a_q10", 10),
    ("PLANT_AUX", "BatteryVoltage"): FwSignal("vbat_v_q8", 8),
    # transmitted (ECU -> plant / vehicle): EtbApp RAM outputs
    ("ETB_ACTUATION", "HBridgeEnable"): FwSignal("hbridge_enable"),
    ("ETB_ACTUATION", "Duty"): FwSignal("duty_q15", 15),
    ("ETB_STATUS", "EcuState"): FwSignal("ecu_state"),
    ("ETB_STATUS", "PositionPct"): FwSignal("pos_pct_q8", 8),
    ("ETB_STATUS", "SetpointPct"): FwSignal("ref_pct_q8", 8),
    ("ETB_CONTROL", "CurrentFeedFwd"): FwSignal("i_ff_a_q10", 10),
    ("ETB_CONTROL", "CurrentFriction"): FwSignal("i_fric_a_q10", 10),
    ("ETB_DIAG", "DtcMask"): FwSignal("dtc_mask"),
    ("ETB_DIAG", "RejectedFrames"): FwSignal("n_rx_rejected"),
    ("ETB_DIAG", "RxTimeouts"): FwSignal("n_rx_timeouts"),
    ("ETB_ADAPT", "FrictionEst"): FwSignal("fc_est_a_q10", 10),
    ("ETB_ADAPT", "PreloadEst"): FwSignal("ic_est_a_q10", 10),
    ("ETB_ADAPT", "AdaptTraceP"): FwSignal("trace_p_q14", 14),
}
