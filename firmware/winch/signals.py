"""The winch's signal map: which firmware variable each DBC signal carries, in which Q format
(the rules are the throttle's: ``firmware/common/signals.py``; checked when the node is built)."""

from __future__ import annotations

from firmware.common.signals import FwSignal

SIGNAL_MAP: dict[tuple[str, str], FwSignal] = {
    # received (vessel / plant -> ECU)
    ("WINCH_HEAVE", "HeavePosition"): FwSignal("heave_m_q11", 11),
    ("WINCH_ENCODER", "EncoderCount"): FwSignal("encoder_count"),
    ("WINCH_AUX", "LineTension"): FwSignal("line_tension_n"),
    ("WINCH_AUX", "PumpPressure"): FwSignal("pump_bar_q6", 6),
    # transmitted (ECU -> plant / vessel): WinchApp RAM outputs
    ("WINCH_VALVE", "ValveVoltage"): FwSignal("valve_v_q12", 12),
    ("WINCH_STATUS", "EcuState"): FwSignal("ecu_state"),
    ("WINCH_STATUS", "PositionRev"): FwSignal("pos_rev_q10", 10),
    ("WINCH_STATUS", "SetpointRev"): FwSignal("sp_rev_q10", 10),
    ("WINCH_CONTROL", "PidVoltage"): FwSignal("pid_v_q12", 12),
    ("WINCH_CONTROL", "CorrectedVoltage"): FwSignal("corr_v_q12", 12),
    ("WINCH_DIAG", "DtcMask"): FwSignal("dtc_mask"),
    ("WINCH_DIAG", "RejectedFrames"): FwSignal("n_rx_rejected"),
    ("WINCH_DIAG", "RxTimeouts"): FwSignal("n_rx_timeouts"),
    ("WINCH_PREDICT", "PredictHeaveMid"): FwSignal("pred_mid_m_q11", 11),
    ("WINCH_PREDICT", "PredictHeaveEnd"): FwSignal("pred_end_m_q11", 11),
    ("WINCH_PREDICT", "PredictValid"): FwSignal("pred_valid"),
}
