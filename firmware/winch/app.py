"""Proportional-valve winch application (active heave compensation): the tasks the executive runs.

Base task (1 ms), in this order:

1. COM receive: E2E-checked frames into their messages' values, timeouts; the encoder and the
   heave are required (a timeout or an invalid stream is a DTC and LIMP), the load pin and pump
   pressure (WINCH_AUX) are monitoring only.
2. Inputs: encoder count to motor angle (rev Q16) with its plausibility check; a fresh heave
   sample into the set-point delay line; the set point for this tick.
3. State machine INIT -> RUN -> LIMP (``firmware.common.ecu_app``; LIMP latches until reset:
   the valve at its neutral, inside the dead band, no dither: the motor stops).
4. In RUN: the paper's PID (eq. 2) on the delayed heave, or the MPC (``winch_controller=mpc``:
   every 10th tick a fast-gradient solve, ``firmware.common.blocks.fgm``, on the calibration's
   model and the reference preview: the delay line's samples, and beyond the newest one the
   heave prediction's; its first move held for the 10 ticks), or the actuator test's ramp;
   then the nonlinear-gain correction, the dead-band correction, the dither, the output
   limits; the control deviation monitor.

The 10 ms task checks the line tension against the overload limit. The 100 ms task runs the
heave prediction (``firmware/winch/predict.py``, with the MPC only) on the newest heave sample.
The RAM outputs are the variables the signal map (``firmware/winch/signals.py``) binds to the
transmitted signals.
"""
# fxp: tick

from __future__ import annotations

from canlayer.com import ComRx
from canlayer.intwidth import I16, I32, U16, U32
from firmware.common.blocks.fgm import FgmState, fgm_solve, fgm_state, fgm_warm_start, rate_box
from firmware.common.ecu_app import E2E_REASON, EcuApp, Supervised
from firmware.common.fixedpoint import mul_q, rshift_round, sat, sub_sat
from firmware.common.states import STATE_RUN
from firmware.winch.blocks import (
    DelayState,
    DitherState,
    EncoderState,
    WinchPidState,
    deadband_correct,
    delay_ahead,
    delay_init,
    delay_push,
    delay_recent,
    delay_sp,
    dither_step,
    encoder_plausible,
    encoder_rev_q16,
    gain_correct,
    winch_pid_reset,
    winch_pid_step,
)
from firmware.winch.calibration import (
    CONTROLLER_MPC,
    MODE_RAMP_TEST,
    MPC_STEP_MS,
    PREVIEW_HOLD,
    PREVIEW_PREDICT,
    WinchCal,
)
from firmware.winch.predict import (
    SLOPE_MS,
    PredictState,
    extrapolate_heave,
    predict_heave,
    predict_state,
    predict_tick,
    predict_update,
)

# DTC bits of the DtcMask signal. (name, what tripped it, unit of the freeze value)
DTC_ENCODER_TIMEOUT = 0
DTC_HEAVE_TIMEOUT = 1
DTC_AUX_TIMEOUT = 2
DTC_ENCODER_E2E = 3
DTC_HEAVE_E2E = 4
DTC_AUX_E2E = 5
DTC_ENCODER_PLAUSIBILITY = 6
DTC_TRACKING = 7
DTC_LINE_OVERLOAD = 8
DTC_WATCHDOG = 9
DTC_INTERNAL = 10
DTC_INFO: dict[int, tuple[str, str, str]] = {
    DTC_ENCODER_TIMEOUT: ("ENCODER_TIMEOUT",
                          "no valid WINCH_ENCODER frame for rx_timeout_periods", "ms"),
    DTC_HEAVE_TIMEOUT: ("HEAVE_TIMEOUT", "no valid WINCH_HEAVE frame for rx_timeout_periods",
                        "ms"),
    DTC_AUX_TIMEOUT: ("AUX_TIMEOUT", "no valid WINCH_AUX frame for rx_timeout_periods", "ms"),
    DTC_ENCODER_E2E: ("ENCODER_E2E", f"WINCH_ENCODER {E2E_REASON}",
                      "frames rejected (WINCH_ENCODER, since start)"),
    DTC_HEAVE_E2E: ("HEAVE_E2E", f"WINCH_HEAVE {E2E_REASON}",
                    "frames rejected (WINCH_HEAVE, since start)"),
    DTC_AUX_E2E: ("AUX_E2E", f"WINCH_AUX {E2E_REASON}", "frames rejected (WINCH_AUX, since start)"),
    DTC_ENCODER_PLAUSIBILITY: (
        "ENCODER_PLAUSIBILITY",
        "the encoder count changed faster than encoder_max_rps between two samples (a jump)",
        "count (the step)"),
    DTC_TRACKING: ("TRACKING_DEVIATION",
                   "|set point - position| above track_limit_rev for track_limit_ms (a stuck "
                   "spool, a lost drive)", "rev Q16 (the deviation)"),
    DTC_LINE_OVERLOAD: ("LINE_OVERLOAD", "line tension above overload_n", "N"),
    DTC_WATCHDOG: ("WATCHDOG", "base task did not complete (software watchdog)", "-"),
    DTC_INTERNAL: ("INTERNAL_ERROR", "a task raised; safe state forced", "-"),
}

# DTCs that force LIMP: all but the monitoring frame's (a stale load pin or pump pressure
# leaves the control running; the overload check then has no data, which its DTC says).
LIMP_DTC_MASK = 0xFFFF & ~(1 << DTC_AUX_TIMEOUT) & ~(1 << DTC_AUX_E2E)

QUARTER = 1 << 16  # the test ramp's phase in Q16 quarter turns (phase_u32 >> 14)


class WinchApp(EcuApp):
    """The winch application, built on the node's COM receive (``com_rx``).

    RAM variables carry their declared widths: position and set point rev Q16 (I32), voltages
    V Q16 inside, Q12 for the bus (``valve_v_q12`` U16, ``pid_v_q12`` I16, ``corr_v_q12``
    I16), the status copies rev Q10 (I32, saturated to the DBC's 16 bits by COM)."""

    limp_dtc_mask = LIMP_DTC_MASK
    dtc_watchdog = DTC_WATCHDOG
    dtc_internal = DTC_INTERNAL
    pos_rev_q16: I32
    sp_rev_q16: I32
    heave_m_q11: I16
    line_tension_n: U16
    valve_v_q12: U16
    pid_v_q12: I16
    corr_v_q12: I16
    pos_rev_q10: I32
    sp_rev_q10: I32
    sat_dir: I32
    track_ticks: I32
    ramp_phase_u32: U32
    mpc_u_q16: I32
    mpc_pos_q16: I32
    mpc_ticks: I32
    pred_mid_m_q11: I16
    pred_end_m_q11: I16
    pred_valid: I32

    def __init__(self, cal: WinchCal, com_rx: ComRx) -> None:
        self.cal = cal
        self._encoder = com_rx["WINCH_ENCODER"]
        self._heave = com_rx["WINCH_HEAVE"]
        self._aux = com_rx["WINCH_AUX"]
        self._i_count = self._encoder.slot("encoder_count")
        self._i_heave = self._heave.slot("heave_m_q11")
        self._i_tension = self._aux.slot("line_tension_n")
        self._init_base(com_rx, (
            Supervised(self._encoder, DTC_ENCODER_TIMEOUT, DTC_ENCODER_E2E, True),
            Supervised(self._heave, DTC_HEAVE_TIMEOUT, DTC_HEAVE_E2E, True),
            Supervised(self._aux, DTC_AUX_TIMEOUT, DTC_AUX_E2E, False)))
        self.s_delay: DelayState = delay_init(cal.delay)
        self.s_pid = WinchPidState()
        self.s_dither = DitherState()
        self.s_enc = EncoderState()
        self.sat_dir = 0
        self.track_ticks = 0
        self.ramp_phase_u32 = 0
        self.pos_rev_q16 = 0
        self.sp_rev_q16 = 0
        self.heave_m_q11 = 0
        self.line_tension_n = 0
        self.valve_v_q12 = rshift_round(cal.neutral_q16, 4)
        self.pid_v_q12 = 0
        self.corr_v_q12 = 0
        self.pos_rev_q10 = 0
        self.sp_rev_q10 = 0
        self.s_mpc: FgmState = fgm_state(cal.mpc)
        self.mpc_u_q16 = 0  # the move applied, held between solves (V Q16)
        self.mpc_pos_q16 = 0  # the position at the last solve (the speed estimate's)
        self.mpc_ticks = 0  # ticks since the last solve
        self.mpc_theta: list[int] = [0] * cal.mpc.n_theta  # the last solve's parameter vector
        self.s_pred: PredictState = predict_state(cal.predict)
        self.pred_mid_m_q11 = 0  # the heave predicted for predict_mid_ms from now
        self.pred_end_m_q11 = 0  # ... and predict_end_ms, the horizon's end (WINCH_PREDICT)
        self.pred_valid = 0

    # ------------------------------------------------------------------ tasks
    def task_1ms(self, tick: int) -> None:
        self.com.process(tick)
        inputs_ok = self._supervise_rx(tick)
        inputs_ok = self._read_inputs(tick) and inputs_ok
        if self.cal.predict.enable:
            self._predict_outputs()
        self._state_step(tick, inputs_ok, self.cal.init_valid_ticks)
        if self.ecu_state == STATE_RUN:
            self._control(tick)
        else:
            self._outputs_off()
        self.pos_rev_q10 = rshift_round(self.pos_rev_q16, 6)
        self.sp_rev_q10 = rshift_round(self.sp_rev_q16, 6)
        self.exec_kick()

    def task_10ms(self, tick: int) -> None:
        aux = self._aux
        if aux.values is None or aux.timed_out or aux.invalid:
            return
        self.line_tension_n = aux.values[self._i_tension]
        if self.line_tension_n > self.cal.overload_n:
            self.dtc.set(DTC_LINE_OVERLOAD, tick, self.line_tension_n)
            self._enter_limp(tick)
            self._outputs_off()

    def task_100ms(self, tick: int) -> None:
        p = self.cal.predict
        hv = self._heave
        if not p.enable or hv.values is None or hv.timed_out or hv.invalid:
            return
        # delay_sp has counted this tick already: the newest sample's age now is one less
        age: I32 = self.s_delay.ticks_since - 1
        predict_update(p, self.s_pred, self.heave_m_q11, age if age > 0 else 0)

    def _predict_outputs(self) -> None:
        """The anchor ages a tick; the two reported predictions, heave m Q11 for
        ``predict_mid_ms`` and ``predict_end_ms`` from now (0 until the first transform)."""
        s = self.s_pred
        predict_tick(s)
        self.pred_valid = s.ready
        if s.ready:
            p = self.cal.predict
            newest_ms, h_n, slope = self._newest_heave()
            self.pred_mid_m_q11 = predict_heave(p, s, self.cal.predict_mid_ms, newest_ms, h_n,
                                                slope)
            self.pred_end_m_q11 = predict_heave(p, s, self.cal.predict_end_ms, newest_ms, h_n,
                                                slope)

    def _newest_heave(self) -> tuple[I32, I32, I32]:
        """The newest heave sample's time (ms from now, <= 0), value and change over the 100 ms
        before it (m Q11), from the delay line: what the prediction continues."""
        d = self.cal.delay
        h_n: I32 = delay_recent(d, self.s_delay, 0)
        return (-(self.s_delay.ticks_since - 1), h_n,
                h_n - delay_recent(d, self.s_delay, SLOPE_MS))

    # ------------------------------------------------------------------ pieces
    def _read_inputs(self, tick: int) -> bool:
        """Encoder to position (with the jump check), heave into the delay line, this tick's
        set point; False when the position cannot be used."""
        hv = self._heave.values
        if hv is not None and self._heave.fresh:
            self.heave_m_q11 = hv[self._i_heave]
            delay_push(self.cal.delay, self.s_delay, self.heave_m_q11)
        self.sp_rev_q16 = delay_sp(self.cal.delay, self.s_delay)
        ev = self._encoder.values
        if ev is None or hv is None:
            return False
        count: I32 = ev[self._i_count]
        step: I32 = sub_sat(count, self.s_enc.last_count)
        if not encoder_plausible(self.cal.encoder, self.s_enc, count, self._encoder.fresh):
            self.dtc.set(DTC_ENCODER_PLAUSIBILITY, tick, step)
            return False
        self.pos_rev_q16 = encoder_rev_q16(self.cal.encoder, count)
        return True

    def _engage(self) -> None:
        """Bumpless start: integral empty, the previous error and position as they are now,
        dither and test ramp from phase 0."""
        winch_pid_reset(self.s_pid, sub_sat(self.sp_rev_q16, self.pos_rev_q16), self.pos_rev_q16)
        self.s_dither.phase_u32 = 0
        self.ramp_phase_u32 = 0
        self.sat_dir = 0
        self.track_ticks = 0
        self.s_mpc = fgm_state(self.cal.mpc)
        self.mpc_u_q16 = 0
        self.mpc_pos_q16 = self.pos_rev_q16
        self.mpc_ticks = 0

    def _outputs_off(self) -> None:
        """Valve at its neutral (inside the dead band: no flow), no dither."""
        self.valve_v_q12 = rshift_round(self.cal.neutral_q16, 4)
        self.pid_v_q12 = 0
        self.corr_v_q12 = 0

    def _ramp_v_q16(self) -> I32:
        """The actuator test's triangle 0 -> +A -> -A -> 0 over one period."""
        x: I32 = self.ramp_phase_u32 >> 14  # quarter turns, Q16: 0 .. 4 << 16
        self.ramp_phase_u32 = (self.ramp_phase_u32 + self.cal.ramp.inc_u32) & 0xFFFFFFFF
        if x < QUARTER:
            tri: I32 = x
        elif x < 3 * QUARTER:
            tri = 2 * QUARTER - x
        else:
            tri = x - 4 * QUARTER
        return mul_q(self.cal.ramp.amp_q16, tri, 16)

    def _control(self, tick: int) -> None:
        cal = self.cal
        if cal.control_mode == MODE_RAMP_TEST:
            u: I32 = self._ramp_v_q16()
        elif cal.controller == CONTROLLER_MPC:
            u = self._mpc_u_q16()
            if self._deviation_lasts(tick):
                return
        else:
            u = winch_pid_step(cal.pid, self.s_pid, self.sp_rev_q16, self.pos_rev_q16,
                               self.sat_dir)
            if self._deviation_lasts(tick):
                return
        u_corr: I32 = gain_correct(cal.gain, u)
        v0: I32 = deadband_correct(cal.deadband, u_corr)
        lim: I32 = cal.pid.u_max_q16
        # saturation seen by the anti-windup: the PID at its bound, or the valve's limits
        # before the dither (the dither touching a limit is no windup)
        if u >= lim or v0 > cal.valve_max_q16:
            self.sat_dir = 1
        elif u <= -lim or v0 < cal.valve_min_q16:
            self.sat_dir = -1
        else:
            self.sat_dir = 0
        v: I32 = sat(v0 + dither_step(cal.dither, self.s_dither), cal.valve_min_q16,
                     cal.valve_max_q16)
        self.valve_v_q12 = rshift_round(v, 4)
        self.pid_v_q12 = rshift_round(u, 4)
        self.corr_v_q12 = rshift_round(u_corr, 4)

    def _mpc_u_q16(self) -> I32:
        """The MPC's move (V Q16): every ``MPC_STEP_MS`` ticks a solve from the state (the
        speed the encoder moved over the last step), the move applied last and the errors of
        the preview (the delay line's samples; beyond the newest, the heave prediction once it
        is ready), each saturated to the range the solver's words are proven for; held in
        between."""
        cal = self.cal
        if self.mpc_ticks > 0:
            self.mpc_ticks -= 1
            return self.mpc_u_q16
        self.mpc_ticks = MPC_STEP_MS - 1
        p = cal.mpc
        pos: I32 = self.pos_rev_q16
        w_max: I32 = cal.mpc_w_max_q16
        e_max: I32 = cal.mpc_e_max_q16
        theta: list[int] = self.mpc_theta  # kept for the bench's cost-gap check (read only)
        theta[0] = sat(sub_sat(pos, self.mpc_pos_q16) * (1000 // MPC_STEP_MS), -w_max, w_max)
        theta[1] = self.mpc_u_q16
        d = cal.delay
        # the set point ahead ticks from now is the heave ahead - delay_ticks from now: a
        # received sample up to the newest one (ticks_since - 1 ticks old), predicted beyond
        known: I32 = d.delay_ticks - (self.s_delay.ticks_since - 1)
        preview: I32 = cal.mpc_preview
        if preview != PREVIEW_HOLD:
            newest_ms, h_n, slope = self._newest_heave()
            curved: bool = preview == PREVIEW_PREDICT and self.s_pred.ready != 0
        i: I32 = 1
        while i <= cal.mpc_np:
            ahead: I32 = i * MPC_STEP_MS
            if preview != PREVIEW_HOLD and ahead > known:
                t: I32 = ahead - d.delay_ticks
                h: I32 = (predict_heave(cal.predict, self.s_pred, t, newest_ms, h_n, slope)
                          if curved else extrapolate_heave(t, newest_ms, h_n, slope))
                r: I32 = mul_q(h, d.rev_per_m_q16, 11)
            else:  # (delay_sp has moved the line to the next tick)
                r = delay_ahead(d, self.s_delay, ahead - 1)
            theta[i + 1] = sat(sub_sat(r, pos), -e_max, e_max)
            i += 1
        self.mpc_pos_q16 = pos
        lo, hi = rate_box(p, self.mpc_u_q16 << 4, cal.mpc_du_max_q20)
        fgm_warm_start(p, self.s_mpc, lo, hi)
        z = fgm_solve(p, self.s_mpc, theta, lo, hi)
        self.mpc_u_q16 = rshift_round(z[0], 4)  # Q20 -> Q16
        return self.mpc_u_q16

    def _deviation_lasts(self, tick: int) -> bool:
        """Control deviation monitor; True (DTC set, LIMP, outputs off) once it trips."""
        e: I32 = sub_sat(self.sp_rev_q16, self.pos_rev_q16)
        if -self.cal.track_limit_q16 <= e <= self.cal.track_limit_q16:
            self.track_ticks = 0
            return False
        self.track_ticks += 1
        if self.track_ticks < self.cal.track_limit_ticks:
            return False
        self.dtc.set(DTC_TRACKING, tick, e)
        self._enter_limp(tick)
        self._outputs_off()
        return True
