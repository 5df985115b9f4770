"""What every ECU application shares: receive supervision, DTCs, the INIT/RUN/LIMP machine.

A target's application (``firmware/etb/app.py``, ``firmware/winch/app.py``) subclasses
:class:`EcuApp` and declares which received messages it supervises
(:class:`Supervised`: the message's box, its timeout DTC, its E2E DTC, and whether the ECU can
run without it), which DTCs force LIMP (``limp_dtc_mask``) and which two DTCs a task failure
sets (``dtc_watchdog``, ``dtc_internal``). The base keeps the rules one place for every target:

* a message that timed out (after its first accepted frame) or whose frames keep failing the
  E2E check (COM's error bucket: *invalid*) sets its DTC with a freeze value (ms since the last
  good frame, or frames rejected); a *required* one also makes the inputs unusable this tick;
* INIT -> RUN after ``init_valid_ticks`` consecutive ticks of usable inputs and no DTC at all;
  a LIMP DTC found before the first engagement shows LIMP, not INIT;
* RUN -> LIMP when the inputs are not usable; LIMP latches until reset;
* a task exception or the task watchdog (``fail_safe``) sets its DTC and forces LIMP; the
  target's ``_outputs_off`` puts the actuator in its safe state.
"""
# fxp: tick

from __future__ import annotations

from dataclasses import dataclass

from canlayer.com import ComRx, RxMessage
from canlayer.intwidth import I32, I64, U8, U16
from firmware.common.dtc import DtcMemory
from firmware.common.executive import FAIL_WATCHDOG
from firmware.common.states import STATE_INIT, STATE_LIMP, STATE_RUN

RX_REJECTED_MAX = 0xFFFF  # the DIAG frames' RejectedFrames is 16 bits, RxTimeouts 8 bits
RX_TIMEOUTS_MAX = 0xFF
E2E_REASON = ("frames keep failing the E2E check (bad CRC, repeated or out-of-sequence "
              "counter): the error bucket reached E2E_ERR_LIMIT")


@dataclass(frozen=True, slots=True)
class Supervised:
    """A received message under supervision: its box, timeout DTC bit, E2E DTC bit, and
    whether the ECU cannot run without it (``required``)."""

    box: RxMessage
    timeout_dtc: U8
    e2e_dtc: U8
    required: bool


class EcuApp:
    """Base of an ECU application (see the module docstring); the subclass sets the class
    constants and calls :meth:`_init_base` from its ``__init__``."""

    ecu_state: U8
    limp_tick: I32
    valid_ticks: I32
    limp_dtc_mask: U16 = 0xFFFF
    dtc_watchdog: U8 = 0
    dtc_internal: U8 = 0

    def _init_base(self, com_rx: ComRx, supervised: tuple[Supervised, ...]) -> None:
        self.com = com_rx
        self.exec_kick = lambda: None  # set by the executive wiring (firmware.node)
        self.dtc = DtcMemory()
        self.supervised = supervised
        self.ecu_state = STATE_INIT
        self.limp_tick = -1
        self.valid_ticks = 0

    # ------------------------------------------------------------------ the shared rules
    def _supervise_rx(self, tick: int) -> bool:
        """Timeouts and E2E validity of the supervised messages (their DTCs); False when a
        required one cannot be used this tick."""
        ok = True
        for s in self.supervised:
            box = s.box
            if box.timed_out:
                if s.required:
                    ok = False
                if box.last_ok_tick >= 0:  # a timeout, not the start-up wait for a first frame
                    self.dtc.set(s.timeout_dtc, tick, tick - box.last_ok_tick)
            if box.invalid:
                if s.required:
                    ok = False
                self.dtc.set(s.e2e_dtc, tick, box.e2e_state.rejected())
        return ok

    def _state_step(self, tick: int, inputs_ok: bool, init_valid_ticks: int) -> None:
        """One step of INIT -> RUN -> LIMP on this tick's input verdict."""
        if self.ecu_state == STATE_INIT:
            if self.dtc.mask & self.limp_dtc_mask:
                # A fault found before the first engagement is a fault: show LIMP, not INIT.
                self._enter_limp(tick)
            else:
                if not inputs_ok:
                    self.valid_ticks = 0
                elif self.valid_ticks < init_valid_ticks:
                    self.valid_ticks += 1
                if self.valid_ticks >= init_valid_ticks and self.dtc.mask == 0:
                    self._engage()
                    self.ecu_state = STATE_RUN
        elif self.ecu_state == STATE_RUN and not inputs_ok:
            self._enter_limp(tick)

    def _enter_limp(self, tick: int) -> None:
        if self.ecu_state != STATE_LIMP:
            self.ecu_state = STATE_LIMP
            self.limp_tick = tick

    def fail_safe(self, tick: int, reason: int) -> None:
        self.dtc.set(self.dtc_watchdog if reason == FAIL_WATCHDOG else self.dtc_internal,
                     tick, 0)
        self._enter_limp(tick)
        self._outputs_off()

    def programming_hold(self, tick: int) -> None:
        """A tick of the UDS programming session: no control, the actuator in its safe state,
        the state LIMP (what the vehicle sees until the reset boots the new image)."""
        self._enter_limp(tick)
        self._outputs_off()
        self.exec_kick()

    # ------------------------------------------------------------------ the target's part
    def _engage(self) -> None:
        """Bumpless start of the control (the target's)."""
        raise NotImplementedError

    def _outputs_off(self) -> None:
        """The actuator's safe state (the target's)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ diagnostics (TX)
    @property
    def dtc_mask(self) -> int:
        return self.dtc.mask

    @property
    def n_rx_rejected(self) -> U16:
        """E2E rejections of every received message, saturated to the signal's 16 bits."""
        n: I64 = self.com.rejected()
        return n if n < RX_REJECTED_MAX else RX_REJECTED_MAX

    @property
    def n_rx_timeouts(self) -> U8:
        """Receive timeouts of every received message, saturated to the signal's 8 bits."""
        n: I64 = self.com.timeouts()
        return n if n < RX_TIMEOUTS_MAX else RX_TIMEOUTS_MAX
