"""Electronic throttle body application: the tasks the executive runs.

Base task (1 ms), in this order (rusEFI's closed-loop pipeline: setpoint -> observe plant ->
open loop -> closed loop -> output, each step able to say "no valid value", which leads to the
safe output):

1. COM receive: E2E-checked frames into their messages' values, timeouts; a message whose
   frames keep being rejected is *invalid* (COM's error bucket): for the sensors or the demand
   that is a DTC and LIMP, as a timeout is; for the battery frame a DTC and the nominal value.
2. Sensors: both TPS to position, range and plausibility checks.
3. State machine INIT -> RUN -> LIMP (LIMP latches until reset: H-bridge off, duty 0, the
   return spring takes the plate to limp-home).
4. In RUN: reference shaper, velocity estimates, feed-forwards (spring + preload, J*a + B*v,
   friction), PID with anti-windup, current PI with battery compensation -> duty.

The RAM outputs (``duty_q15``, ``hbridge_enable``, the status values) are the variables the
signal map (``firmware/etb/signals.py``) binds to the transmitted signals; COM transmit reads
them after the tasks.
"""
# fxp: tick

from __future__ import annotations

from canlayer.com import ComRx
from canlayer.intwidth import I16, I32, I64, U8, U16
from firmware.common.blocks.feedforward import inertia_ff
from firmware.common.blocks.filters import lowpass_init, lowpass_out
from firmware.common.blocks.friction import (
    FRICTION_ADAPTIVE,
    friction_comp,
    plate_velocity_step,
)
from firmware.common.blocks.pid import PidState, pid_hand_over, pid_step
from firmware.common.blocks.shaper import ShaperState, shaper_reset, shaper_step
from firmware.common.blocks.velocity import VelocityState, velocity_step
from firmware.common.ecu_app import E2E_REASON, EcuApp, Supervised
from firmware.common.fixedpoint import add_sat, sat
from firmware.common.states import STATE_RUN
from firmware.etb.adapt import adapt_init, adapt_step, estimates_q10, trace_p_q14
from firmware.etb.blocks import (
    DS_IMPLAUSIBLE,
    DS_RANGE1,
    DS_RANGE2,
    CurrentPiState,
    DualSensorState,
    current_pi_reset,
    current_pi_step,
    dual_sensor_step,
    spring_ff,
)
from firmware.etb.calibration import EtbCal

# DTC bits of the DtcMask signal. (name, what tripped it, unit of the freeze value)
DTC_TPS1_RANGE = 0
DTC_TPS2_RANGE = 1
DTC_TPS_PLAUSIBILITY = 2
DTC_SENSOR_TIMEOUT = 3
DTC_DEMAND_TIMEOUT = 4
DTC_AUX_TIMEOUT = 5
DTC_WATCHDOG = 6
DTC_INTERNAL = 7
DTC_SENSOR_E2E = 8
DTC_DEMAND_E2E = 9
DTC_AUX_E2E = 10
DTC_INFO: dict[int, tuple[str, str, str]] = {
    DTC_TPS1_RANGE: ("TPS1_RANGE", "TPS1 count outside the valid band (short or open)", "count"),
    DTC_TPS2_RANGE: ("TPS2_RANGE", "TPS2 count outside the valid band (short or open)", "count"),
    DTC_TPS_PLAUSIBILITY: (
        "TPS_PLAUSIBILITY",
        "TPS1 and TPS2 disagree by more than tps_plaus_pct for longer than tps_plaus_ms",
        "pct_q8 (TPS1 - TPS2)",
    ),
    DTC_SENSOR_TIMEOUT: ("SENSOR_TIMEOUT", "no valid ETB_SENSORS frame for rx_timeout_periods",
                         "ms"),
    DTC_DEMAND_TIMEOUT: (
        "DEMAND_TIMEOUT", "no valid THROTTLE_DEMAND frame for rx_timeout_periods", "ms"),
    DTC_AUX_TIMEOUT: ("AUX_TIMEOUT", "no valid PLANT_AUX frame for rx_timeout_periods", "ms"),
    DTC_WATCHDOG: ("WATCHDOG", "base task did not complete (software watchdog)", "-"),
    DTC_INTERNAL: ("INTERNAL_ERROR", "a task raised; safe state forced", "-"),
    DTC_SENSOR_E2E: ("SENSOR_E2E", f"ETB_SENSORS {E2E_REASON}",
                     "frames rejected (ETB_SENSORS, since start)"),
    DTC_DEMAND_E2E: ("DEMAND_E2E", f"THROTTLE_DEMAND {E2E_REASON}",
                     "frames rejected (THROTTLE_DEMAND, since start)"),
    DTC_AUX_E2E: ("AUX_E2E", f"PLANT_AUX {E2E_REASON}",
                  "frames rejected (PLANT_AUX, since start)"),
}

# DTCs that force LIMP. A stale or invalid battery voltage (AUX_TIMEOUT, AUX_E2E) only falls
# back to the nominal 14 V, like rusEFI without a battery reading; it still keeps the ECU from
# engaging.
LIMP_DTC_MASK = 0xFFFF & ~(1 << DTC_AUX_TIMEOUT) & ~(1 << DTC_AUX_E2E)

VBAT_DEFAULT_Q8 = 14 * 256  # used until the first PLANT_AUX frame (rusEFI's nominal 14 V)
DEMAND_MAX_Q8 = 100 * 256  # 100 % of travel


class EtbApp(EcuApp):
    """The ETB application, built on the node's COM receive (``com_rx``); supervision, DTCs
    and the INIT/RUN/LIMP machine are the shared ones (``firmware.common.ecu_app``).

    The RAM variables below carry their declared widths (the width-checked mode enforces them on
    every store): positions, setpoint and reference are I16 Q8 % (-128 .. 128 %), currents I32
    Q10 A (saturated to the current limit), duty I16 Q15.
    """

    limp_dtc_mask = LIMP_DTC_MASK
    dtc_watchdog = DTC_WATCHDOG
    dtc_internal = DTC_INTERNAL
    pos_pct_q8: I16
    pos1_pct_q8: I16
    pos2_pct_q8: I16
    demand_pct_q8: I16
    ref_pct_q8: I16
    i_meas_a_q10: I16
    vbat_v_q8: U16
    i_cmd_a_q10: I32
    i_ff_a_q10: I32
    i_fric_a_q10: I32
    duty_q15: I16
    hbridge_enable: U8
    sat_dir: I32
    s_v_plan: I64
    fc_est_a_q10: I32
    ic_est_a_q10: I32
    fs_est_a_q10: I32
    preload_used_q10: I32

    def __init__(self, cal: EtbCal, com_rx: ComRx) -> None:
        self.cal = cal
        self._sensors = com_rx["ETB_SENSORS"]
        self._demand = com_rx["THROTTLE_DEMAND"]
        self._aux = com_rx["PLANT_AUX"]
        self._i_tps1 = self._sensors.slot("tps1_adc_raw")
        self._i_tps2 = self._sensors.slot("tps2_adc_raw")
        self._i_cur = self._sensors.slot("i_motor_a_q10")
        self._i_dem = self._demand.slot("demand_pct_q8")
        self._i_vbat = self._aux.slot("vbat_v_q8")
        # the sensors and the demand are required; a stale battery voltage only falls back
        self._init_base(com_rx, (
            Supervised(self._sensors, DTC_SENSOR_TIMEOUT, DTC_SENSOR_E2E, True),
            Supervised(self._demand, DTC_DEMAND_TIMEOUT, DTC_DEMAND_E2E, True),
            Supervised(self._aux, DTC_AUX_TIMEOUT, DTC_AUX_E2E, False)))
        # block states
        self.s_tps = DualSensorState()
        self.s_vel_d = VelocityState()
        self.s_vel_f = VelocityState()
        self.s_v_plan = lowpass_init(0)  # planned plate velocity (friction compensator)
        self.s_shaper = ShaperState()
        self.s_pid = PidState()
        self.s_cur = CurrentPiState()
        self.s_adapt = adapt_init(cal.adapt)
        self.fc_est_a_q10, self.ic_est_a_q10, self.fs_est_a_q10 = estimates_q10(self.s_adapt)
        self.preload_used_q10 = self.ic_est_a_q10
        self.sat_dir = 0
        # RAM outputs / measurements (transmitted through the signal map, and reported)
        self.pos_pct_q8 = 0
        self.pos1_pct_q8 = 0
        self.pos2_pct_q8 = 0
        self.demand_pct_q8 = 0
        self.ref_pct_q8 = 0
        self.i_meas_a_q10 = 0
        self.vbat_v_q8 = VBAT_DEFAULT_Q8
        self.i_cmd_a_q10 = 0
        self.i_ff_a_q10 = 0
        self.i_fric_a_q10 = 0
        self.duty_q15 = 0
        self.hbridge_enable = 0

    # ------------------------------------------------------------------ tasks
    def task_1ms(self, tick: int) -> None:
        self.com.process(tick)
        inputs_ok = self._supervise_rx(tick)
        sensors_ok = inputs_ok and self._read_sensors(tick)
        self._state_step(tick, sensors_ok, self.cal.init_valid_ticks)
        if sensors_ok:
            self._adapt()
        if self.ecu_state == STATE_RUN:
            self._control()
        else:
            self._outputs_off()
        self.exec_kick()

    def task_10ms(self, tick: int) -> None:
        # Battery voltage is a 10 ms measurement; a stale one falls back to nominal.
        aux = self._aux
        if aux.values is not None and not aux.timed_out and not aux.invalid:
            self.vbat_v_q8 = aux.values[self._i_vbat]
        else:
            self.vbat_v_q8 = VBAT_DEFAULT_Q8

    def task_100ms(self, tick: int) -> None:
        return None

    # ------------------------------------------------------------------ diagnostics (TX)
    @property
    def trace_p_q14(self) -> I32:
        """trace(P) of the friction estimator, Q14 (ETB_ADAPT.AdaptTraceP)."""
        return trace_p_q14(self.cal.adapt, self.s_adapt)

    # ------------------------------------------------------------------ pieces
    def _adapt(self) -> None:
        """Friction observer and RLS on this tick's sample (``firmware.etb.adapt``); updates
        only in RUN. The estimates feed the compensator from the next line on."""
        adapt_step(self.cal.adapt, self.s_adapt, self.pos_pct_q8, self.i_meas_a_q10,
                   self._sensors.fresh, self.ecu_state == STATE_RUN, self.sat_dir != 0)
        self.fc_est_a_q10, self.ic_est_a_q10, self.fs_est_a_q10 = estimates_q10(self.s_adapt)

    def _read_sensors(self, tick: int) -> bool:
        v = self._sensors.values
        d = self._demand.values
        if v is None or d is None:
            return False
        c1 = v[self._i_tps1]
        c2 = v[self._i_tps2]
        pos, p1, p2, flags = dual_sensor_step(self.cal.tps, self.s_tps, c1, c2)
        self.pos_pct_q8, self.pos1_pct_q8, self.pos2_pct_q8 = pos, p1, p2
        self.i_meas_a_q10 = v[self._i_cur]
        self.demand_pct_q8 = sat(d[self._i_dem], 0, DEMAND_MAX_Q8)
        if flags & DS_RANGE1:
            self.dtc.set(DTC_TPS1_RANGE, tick, c1)
        if flags & DS_RANGE2:
            self.dtc.set(DTC_TPS2_RANGE, tick, c2)
        if flags & DS_IMPLAUSIBLE:
            self.dtc.set(DTC_TPS_PLAUSIBILITY, tick, p1 - p2)
        return flags == 0

    def _engage(self) -> None:
        """Bumpless start: reference at the measured position, integrators empty."""
        shaper_reset(self.s_shaper, self.pos_pct_q8)
        self.s_pid.int_q26 = 0
        self.s_v_plan = lowpass_init(0)
        current_pi_reset(self.s_cur)
        self.preload_used_q10 = self.ic_est_a_q10
        self.sat_dir = 0

    def _outputs_off(self) -> None:
        self.duty_q15 = 0
        self.hbridge_enable = 0
        self.i_cmd_a_q10 = 0
        self.ref_pct_q8 = self.pos_pct_q8
        # keep the velocity estimates warm so a restart is bumpless
        fresh = self._sensors.fresh
        velocity_step(self.cal.vel_d, self.s_vel_d, self.pos_pct_q8, fresh)
        velocity_step(self.cal.vel_fric, self.s_vel_f, self.pos_pct_q8, fresh)

    def _control(self) -> None:
        cal = self.cal
        pos = self.pos_pct_q8
        r, v_ref, a_ref = shaper_step(cal.shaper, self.s_shaper, self.demand_pct_q8)
        self.ref_pct_q8 = r
        fresh = self._sensors.fresh  # False: pos is a held sample (rejected/late frame)
        v_d = velocity_step(cal.vel_d, self.s_vel_d, pos, fresh)
        v_f = velocity_step(cal.vel_fric, self.s_vel_f, pos, fresh)
        e = r - pos
        if cal.friction.mode == FRICTION_ADAPTIVE:
            pre = self.ic_est_a_q10
            i_ff = spring_ff(cal.spring, r, pre)
            if pre != self.preload_used_q10:
                pid_hand_over(cal.pid, self.s_pid,
                              i_ff - spring_ff(cal.spring, r, self.preload_used_q10))
                self.preload_used_q10 = pre
        else:
            i_ff = spring_ff(cal.spring, r)
        if cal.ff_dynamic_enable:
            i_ff = add_sat(i_ff, inertia_ff(cal.inertia, v_ref, a_ref))
        self.s_v_plan = plate_velocity_step(cal.friction, self.s_v_plan, v_ref)
        i_fric = friction_comp(cal.friction, v_f, v_ref, e, lowpass_out(self.s_v_plan),
                               self.fc_est_a_q10, self.fs_est_a_q10)
        i_pid = pid_step(cal.pid, self.s_pid, e, v_ref, v_d, self.sat_dir)
        lim = cal.i_limit_q10
        i_raw: I64 = i_pid + i_ff + i_fric
        i_cmd = sat(i_raw, -lim, lim)
        duty, duty_sat = current_pi_step(
            cal.current, self.s_cur, i_cmd, self.i_meas_a_q10, v_ref, self.vbat_v_q8
        )
        self.sat_dir = duty_sat if duty_sat else (1 if i_raw > lim else -1 if i_raw < -lim else 0)
        self.i_ff_a_q10 = i_ff
        self.i_fric_a_q10 = i_fric
        self.i_cmd_a_q10 = i_cmd
        self.duty_q15 = duty
        self.hbridge_enable = 1
