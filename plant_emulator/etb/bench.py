"""The emulated throttle body and the vehicle's demand, bound to the frames of ``dbc/etb.dbc``.

Per tick ``k`` (``PlantNode`` calls these): ``begin_tick`` samples both TPS and the current
sense at ``t = k`` ms; ``tx_values`` gives ``THROTTLE_DEMAND`` (the setpoint profile, Q8 %,
rounded half up and clamped to 0..100 %), ``ETB_SENSORS`` and ``PLANT_AUX`` (battery, Q8 V);
``on_rx`` takes the accepted ``ETB_ACTUATION`` (the H-bridge holds it, as a driver does) and the
ECU's status values for the trace; ``integrate`` records trace row ``k`` (state at ``t = k`` and
the command applied over ``[k, k+1]``) and steps the plant one tick. A command that timed out
switches the bridge off.

The throttle's own faults (``T`` in seconds; ``apply_fault`` at tick T):

* ``tps2-offset:PCT@T``   TPS2 reports the position + PCT % from T on
* ``friction-scale:F@T``  wear: Coulomb and static friction times F from T on (a later one
  replaces the factor; the nominal plant's values, not the worn ones, are multiplied)
* ``preload-scale:F@T``   the spring preload times F from T on (likewise)
* ``friction-drift:F/S@T``  wear that goes on: from T on, Coulomb and static friction times
  ``F**((t - T)/S)``, a factor F every S seconds (``friction-drift:F@T``: S = 1; a factor
  F < 1 is friction that falls, e.g. running in), on top of ``friction-scale``; it stops
  growing at ``FACTOR_MAX`` (1000) times
* F is a factor in (0, 1000], S seconds > 0 (``plant_emulator.faults``)

The trace's ``fc_true_a``, ``fs_true_a`` and ``preload_true_a`` are the plant's true Coulomb
friction, static friction and preload at tick ``k`` (wear included) in the ECU's current units,
A = torque / Km: what an online estimator in the ECU should converge to.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from canlayer.dbc import BusSpec
from canlayer.timebase import TICK_US
from plant_emulator.etb.model import EtbPlant, tps_counts_to_pct
from plant_emulator.etb.params import etb_params
from plant_emulator.faults import FACTOR_MAX, Fault
from plant_emulator.quantize import round_half_up

DEMAND_MAX_Q8 = 100 << 8  # DemandPct is 0..100 % in the DBC
Q8 = 256.0
Q10 = 1024.0
Q15 = 32768.0

TRACE_COLUMNS = (
    "setpoint_pct", "pos_pct", "vel_pct_s", "tps1_raw", "tps2_raw", "tps1_pct", "tps2_pct",
    "i_motor_a", "i_meas_a", "duty", "hbridge", "ecu_ref_pct", "i_ff_a", "i_fric_a", "stuck",
    "fc_est_a", "ic_est_a", "trace_p", "fc_true_a", "fs_true_a", "preload_true_a",
)
Q14 = 16384.0
FAULT_KINDS = {"tps2-offset": "PCT", "friction-scale": "F", "preload-scale": "F",
               "friction-drift": "F/S"}
_LOG_FACTOR_MAX = math.log(FACTOR_MAX)


class EtbBench:
    trace_columns = TRACE_COLUMNS

    def __init__(self, spec: BusSpec, setpoints_pct: Sequence[float], seed: int,
                 plant: Mapping[str, float | int] | None = None) -> None:
        """``plant``: resolved values of ``PLANT_PARAMS`` (None: the defaults)."""
        self.plant = EtbPlant(etb_params(plant), seed=seed)
        self.setpoints = setpoints_pct  # per-tick, % (chunked: len() and [k])
        lay = {name: spec[name].layout for name in
               ("THROTTLE_DEMAND", "ETB_SENSORS", "PLANT_AUX", "ETB_ACTUATION", "ETB_STATUS",
                "ETB_CONTROL", "ETB_ADAPT")}
        self._n = {name: len(layout.names) for name, layout in lay.items()}
        self._i_demand = lay["THROTTLE_DEMAND"].index("DemandPct")
        s = lay["ETB_SENSORS"]
        self._i_sensors = (s.index("Tps1Raw"), s.index("Tps2Raw"), s.index("MotorCurrent"))
        self._i_vbat = lay["PLANT_AUX"].index("BatteryVoltage")
        a = lay["ETB_ACTUATION"]
        self._i_enable, self._i_duty = a.index("HBridgeEnable"), a.index("Duty")
        self._i_ref = lay["ETB_STATUS"].index("SetpointPct")
        c = lay["ETB_CONTROL"]
        self._i_ff, self._i_fric = c.index("CurrentFeedFwd"), c.index("CurrentFriction")
        ad = lay["ETB_ADAPT"]
        self._i_adapt = (ad.index("FrictionEst"), ad.index("PreloadEst"), ad.index("AdaptTraceP"))
        self.adapt_raw = (0, 0, 0)  # the ECU's estimates as last received (Q10, Q10, Q14)
        self._k = 0
        self._sensors = (0, 0, 0)
        self.duty_q15 = 0
        self.enable = 0
        self.ecu_ref_q8 = 0
        self.i_ff_q10 = 0
        self.i_fric_q10 = 0
        self.friction_step = 1.0  # friction-scale's factor
        self._drift: tuple[float, float, int] | None = None  # friction-drift: (ln F, S ticks, T)
        self._sp_k, self._sp = -1, 0.0  # the setpoint of tick _sp_k (begin_tick)
        self._tr: dict[str, np.ndarray] | None = None  # integrate's trace columns, as last seen
        self._cols: tuple[np.ndarray, ...] = ()
        self._tps_memo: tuple[dict[int, float], dict[int, float]] = ({}, {})

    # ------------------------------------------------------------------ bus side
    def apply_fault(self, fault: Fault, k: int) -> None:
        if fault.kind == "tps2-offset":
            self.plant.tps2_offset_pct = float(fault.value or 0.0)
        elif fault.kind == "friction-scale":
            self.friction_step = float(fault.value or 1.0)
            self.plant.friction_scale = self.friction_step * self._drift_factor(k)
        elif fault.kind == "preload-scale":
            self.plant.preload_scale = float(fault.value or 1.0)
        elif fault.kind == "friction-drift":
            period_ticks = float(fault.period_s or 1.0) * 1e6 / TICK_US
            self._drift = (math.log(float(fault.value or 1.0)), period_ticks, k)

    def _drift_factor(self, k: int) -> float:
        """``F**((k - T)/S)`` of ``friction-drift`` at tick ``k`` (1 without one), at most
        ``FACTOR_MAX``."""
        if self._drift is None:
            return 1.0
        log_f, period_ticks, k0 = self._drift
        x = log_f * ((k - k0) / period_ticks)
        return FACTOR_MAX if x >= _LOG_FACTOR_MAX else math.exp(x)

    def begin_tick(self, k: int) -> None:
        self._k = k
        self._sensors = self.plant.sample_sensors()
        self._sp_k, self._sp = k, self.setpoints[k]  # the demand's and the trace's

    def tx_values(self, message: str) -> list[int]:
        v = [0] * self._n[message]
        if message == "ETB_SENSORS":
            for i, x in zip(self._i_sensors, self._sensors, strict=True):
                v[i] = x
        elif message == "THROTTLE_DEMAND":
            sp = round_half_up(float(self._sp if self._k == self._sp_k else self.setpoints[self._k])
                               * Q8)
            v[self._i_demand] = min(max(sp, 0), DEMAND_MAX_Q8)
        elif message == "PLANT_AUX":
            v[self._i_vbat] = self.plant.vbat_q8_raw()
        else:
            raise KeyError(f"the ETB bench does not send {message}")
        return v

    def on_rx(self, message: str, values: tuple[int, ...], k: int) -> None:
        if message == "ETB_ACTUATION":
            self.enable, self.duty_q15 = values[self._i_enable], values[self._i_duty]
        elif message == "ETB_STATUS":
            self.ecu_ref_q8 = values[self._i_ref]
        elif message == "ETB_CONTROL":
            self.i_ff_q10, self.i_fric_q10 = values[self._i_ff], values[self._i_fric]
        elif message == "ETB_ADAPT":
            self.adapt_raw = tuple(values[i] for i in self._i_adapt)

    # ------------------------------------------------------------------ physics
    def integrate(self, k: int, command_timed_out: bool, tr: dict[str, np.ndarray],
                  i: int) -> None:
        """Trace row ``i`` of the current chunk is tick ``k``; then step the plant."""
        if command_timed_out:
            self.enable, self.duty_q15 = 0, 0
        duty = self.duty_q15 / Q15
        en = bool(self.enable)
        p = self.plant
        pp = p.params
        if self._drift is not None:
            p.friction_scale = self.friction_step * self._drift_factor(k)
        tps1, tps2, i_q10 = self._sensors
        if tr is not self._tr:  # the writer's column arrays, in TRACE_COLUMNS order
            self._tr = tr
            self._cols = tuple(tr[c] for c in TRACE_COLUMNS)
        (c_sp, c_pos, c_vel, c_tps1, c_tps2, c_tps1_pct, c_tps2_pct, c_i, c_i_meas, c_duty,
         c_hb, c_ref, c_ff, c_fric, c_stuck, c_fc, c_ic, c_tp, c_fc_true, c_fs_true,
         c_pre_true) = self._cols
        c_sp[i] = self._sp if k == self._sp_k else self.setpoints[k]
        travel = pp.travel_rad
        c_pos[i] = p.pos_rad / travel * 100.0  # p.pos_pct, p.vel_pct_s
        c_vel[i] = p.vel_rad_s / travel * 100.0
        c_tps1[i] = tps1
        c_tps2[i] = tps2
        c_tps1_pct[i] = self._tps_pct(tps1, 1)
        c_tps2_pct[i] = self._tps_pct(tps2, 2)
        c_i[i] = p.i_a
        c_i_meas[i] = i_q10 / Q10
        c_duty[i] = duty if en else 0.0
        c_hb[i] = 1.0 if en else 0.0
        c_ref[i] = self.ecu_ref_q8 / Q8
        c_ff[i] = self.i_ff_q10 / Q10
        c_fric[i] = self.i_fric_q10 / Q10
        c_stuck[i] = 1.0 if p.vel_rad_s == 0.0 else 0.0  # p.stuck
        fc, ic, tp = self.adapt_raw
        c_fc[i] = fc / Q10
        c_ic[i] = ic / Q10
        c_tp[i] = tp / Q14
        km = pp.km  # p.coulomb_now, p.static_now, p.preload_now over Km
        c_fc_true[i] = pp.coulomb * p.friction_scale / km
        c_fs_true[i] = pp.static * p.friction_scale / km
        c_pre_true[i] = pp.spring_preload * p.preload_scale / km
        p.step_tick(duty, en)

    def _tps_pct(self, raw: int, sensor: int) -> float:
        """``tps_counts_to_pct`` of the plant's parameters, kept per count (a count repeats)."""
        memo = self._tps_memo[sensor - 1]
        pct = memo.get(raw)
        if pct is None:
            pct = memo[raw] = tps_counts_to_pct(raw, sensor, self.plant.params)
        return pct
