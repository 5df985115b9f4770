"""The emulated winch and the vessel's heave, bound to the frames of ``dbc/winch.dbc``.

Per tick ``k`` (``PlantNode`` calls these): ``begin_tick`` samples the encoder at ``t = k`` ms
(and, on the ticks ``WINCH_AUX`` is due, the load pin and the pump pressure); ``tx_values``
gives ``WINCH_HEAVE`` (the heave profile, Q11 m, rounded half up and clamped to the signal),
``WINCH_ENCODER`` (counts, int32) and ``WINCH_AUX`` (tension N, pump pressure Q6 bar, both
clamped to 0..65535); ``on_rx`` takes the accepted ``WINCH_VALVE`` (the valve driver holds the
last ``ValveVoltage``, Q12 V) and the ECU's status and control terms for the trace;
the ECU's heave prediction (``WINCH_PREDICT``: ``pred_mid_m`` and ``pred_end_m`` as last
received, ``pred_rx`` 1 on the ticks a frame arrived, for the prediction error metric);
``integrate`` records trace row ``k`` (state at ``t = k``, the valve voltage applied over
``[k, k+1]``) and steps the plant one tick. Before the first command, and from a command timeout
until the next accepted one, the valve sits at the neutral voltage (the dead-band centre,
(4.37 + 7.12)/2 = 5.745 V): a PVE driver's fault reaction.

The winch's own faults (``T`` in seconds; ``apply_fault`` at tick T):

* ``encoder-jump:COUNTS@T``  the encoder count jumps by COUNTS from T on (an added offset;
  COUNTS is a plain number, may be negative, rounded half up to whole counts; a later one adds)
* ``load-step:NEWTONS@T``    the line load changes by NEWTONS from T on (may be negative; a later
  one adds; the tension never goes below 0)
* ``spool-stuck:MS@T``       the spool holds its position for MS ms from T (the solenoid and the
  play go on; an overlapping one extends the hold to the later end)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from canlayer.dbc import BusSpec
from canlayer.timebase import TICK_US
from plant_emulator.faults import Fault
from plant_emulator.quantize import round_half_up
from plant_emulator.winch.model import WinchPlant
from plant_emulator.winch.params import winch_params

Q6 = 64.0
Q10 = 1024.0
Q11 = 2048.0
Q12 = 4096.0
_INT16 = (-(1 << 15), (1 << 15) - 1)
_INT32 = (-(1 << 31), (1 << 31) - 1)
_UINT16_MAX = (1 << 16) - 1

TRACE_COLUMNS = (
    "heave_m", "sp_rev", "pos_rev", "speed_rps", "line_speed_m_s", "enc_count", "valve_v",
    "spool_v", "flow_lpm", "p_pump_bar", "p_load_bar", "power_in_w", "power_out_w",
    "tension_n", "ecu_sp_rev", "ecu_pos_rev", "pid_v", "corr_v", "spool_stuck",
    "pred_mid_m", "pred_end_m", "pred_rx",
)
FAULT_KINDS = {"encoder-jump": "COUNTS", "load-step": "NEWTONS", "spool-stuck": "MS"}


def _clamp(x: int, lo: int, hi: int) -> int:
    return lo if x < lo else hi if x > hi else x


class WinchBench:
    trace_columns = TRACE_COLUMNS

    def __init__(self, spec: BusSpec, setpoints_heave_m: Sequence[float], seed: int,
                 plant: Mapping[str, float | int] | None = None) -> None:
        """``plant``: resolved values of ``PLANT_PARAMS`` (None: the defaults)."""
        self.plant = WinchPlant(winch_params(plant), seed=seed)
        self.setpoints = setpoints_heave_m  # per-tick heave, m (chunked: len() and [k])
        p = self.plant.params
        self._rev_per_m = 1.0 / p.line_per_rev_m
        self._neutral_v = p.neutral_v
        lay = {name: spec[name].layout for name in
               ("WINCH_HEAVE", "WINCH_ENCODER", "WINCH_AUX", "WINCH_VALVE", "WINCH_STATUS",
                "WINCH_CONTROL", "WINCH_PREDICT")}
        self._n = {name: len(layout.names) for name, layout in lay.items()}
        self._i_heave = lay["WINCH_HEAVE"].index("HeavePosition")
        self._i_enc = lay["WINCH_ENCODER"].index("EncoderCount")
        aux = lay["WINCH_AUX"]
        self._i_tension, self._i_pressure = aux.index("LineTension"), aux.index("PumpPressure")
        self._aux_period = spec["WINCH_AUX"].cycle_ticks or 1
        self._i_valve = lay["WINCH_VALVE"].index("ValveVoltage")
        st = lay["WINCH_STATUS"]
        self._i_status = (st.index("SetpointRev"), st.index("PositionRev"))
        c = lay["WINCH_CONTROL"]
        self._i_control = (c.index("PidVoltage"), c.index("CorrectedVoltage"))
        pr = lay["WINCH_PREDICT"]
        self._i_predict = (pr.index("PredictHeaveMid"), pr.index("PredictHeaveEnd"),
                           pr.index("PredictValid"))
        self.valve_q12: int | None = None  # the held command (None: none yet, or timed out)
        self.ecu_sp_q10 = 0
        self.ecu_pos_q10 = 0
        self.pid_q12 = 0
        self.corr_q12 = 0
        self.pred_q11 = (0, 0)  # the ECU's predictions, as last received (valid ones only)
        self.pred_rx_k = -1  # the tick the last valid one arrived
        self.stuck_until = -1  # spool-stuck holds the spool in ticks k < stuck_until
        self._k = 0
        self._sp_k, self._sp = -1, 0.0  # the heave of tick _sp_k (begin_tick)
        self._enc = 0
        self._aux = (0, 0)
        self._hyd = self.plant.hydraulics()
        self._tr: dict[str, np.ndarray] | None = None  # integrate's trace columns, as last seen
        self._cols: tuple[np.ndarray, ...] = ()

    # ------------------------------------------------------------------ bus side
    def apply_fault(self, fault: Fault, k: int) -> None:
        value = float(fault.value or 0.0)
        if fault.kind == "encoder-jump":
            self.plant.encoder_offset += round_half_up(value)
        elif fault.kind == "load-step":
            self.plant.fault_load_n += value
        elif fault.kind == "spool-stuck":
            self.stuck_until = max(self.stuck_until, k + fault.count * 1000 // TICK_US)

    def begin_tick(self, k: int) -> None:
        p = self.plant
        self._k = k
        self._sp_k, self._sp = k, self.setpoints[k]
        self._enc = _clamp(p.encoder_count(), *_INT32)
        self._hyd = h = p.hydraulics()
        if k % self._aux_period == 0:
            tension = _clamp(round_half_up(p.sample_tension_n()), 0, _UINT16_MAX)
            pressure = _clamp(round_half_up(h.p_pump_bar * Q6), 0, _UINT16_MAX)
            self._aux = (tension, pressure)

    def _heave(self, k: int) -> float:
        return float(self._sp if k == self._sp_k else self.setpoints[k])

    def tx_values(self, message: str) -> list[int]:
        v = [0] * self._n[message]
        if message == "WINCH_ENCODER":
            v[self._i_enc] = self._enc
        elif message == "WINCH_HEAVE":
            v[self._i_heave] = _clamp(round_half_up(self._heave(self._k) * Q11), *_INT16)
        elif message == "WINCH_AUX":
            v[self._i_tension], v[self._i_pressure] = self._aux
        else:
            raise KeyError(f"the winch bench does not send {message}")
        return v

    def on_rx(self, message: str, values: tuple[int, ...], k: int) -> None:
        if message == "WINCH_VALVE":
            self.valve_q12 = values[self._i_valve]
        elif message == "WINCH_STATUS":
            self.ecu_sp_q10, self.ecu_pos_q10 = (values[i] for i in self._i_status)
        elif message == "WINCH_CONTROL":
            self.pid_q12, self.corr_q12 = (values[i] for i in self._i_control)
        elif message == "WINCH_PREDICT":
            i_mid, i_end, i_valid = self._i_predict
            if values[i_valid]:
                self.pred_q11 = (values[i_mid], values[i_end])
                self.pred_rx_k = k
        # WINCH_DIAG: the ECU's diagnostics are in its own report, not the plant's trace

    # ------------------------------------------------------------------ physics
    def valve_v(self, command_timed_out: bool) -> float:
        """The voltage the valve driver applies: the held command, neutral without one."""
        if command_timed_out:
            self.valve_q12 = None
        q12 = self.valve_q12
        return self._neutral_v if q12 is None else q12 / Q12

    def integrate(self, k: int, command_timed_out: bool, tr: dict[str, np.ndarray],
                  i: int) -> None:
        """Trace row ``i`` of the current chunk is tick ``k``; then step the plant."""
        v = self.valve_v(command_timed_out)
        p = self.plant
        stuck = p.spool_stuck = k < self.stuck_until
        if tr is not self._tr:  # the writer's column arrays, in TRACE_COLUMNS order
            self._tr = tr
            self._cols = tuple(tr[c] for c in TRACE_COLUMNS)
        (c_heave, c_sp, c_pos, c_speed, c_line, c_enc, c_valve, c_spool, c_flow, c_pp, c_pl,
         c_pin, c_pout, c_ten, c_esp, c_epos, c_pid, c_corr, c_stuck, c_pmid, c_pend,
         c_prx) = self._cols
        heave = self._heave(k)
        c_heave[i] = heave
        c_sp[i] = heave * self._rev_per_m
        c_pos[i] = p.angle_rev
        c_speed[i] = p.speed_rps
        c_line[i] = p.speed_rps * p.params.line_per_rev_m
        c_enc[i] = self._enc
        c_valve[i] = v
        c_spool[i] = p.spool_v
        h = self._hyd
        c_flow[i] = h.flow_lpm
        c_pp[i] = h.p_pump_bar
        c_pl[i] = h.dp_bar
        c_pin[i] = h.power_in_w
        c_pout[i] = h.power_out_w
        c_ten[i] = p.tension_n
        c_esp[i] = self.ecu_sp_q10 / Q10
        c_epos[i] = self.ecu_pos_q10 / Q10
        c_pid[i] = self.pid_q12 / Q12
        c_corr[i] = self.corr_q12 / Q12
        c_stuck[i] = 1.0 if stuck else 0.0
        c_pmid[i] = self.pred_q11[0] / Q11
        c_pend[i] = self.pred_q11[1] / Q11
        c_prx[i] = 1.0 if self.pred_rx_k == k else 0.0
        p.step_tick(v)
