"""Firmware executive: fixed-order periodic tasks, tick counter, software watchdog.

``Executive.tick()`` is the 1 ms timer interrupt of a real ECU. It runs the base task every
tick, then the 10 ms task and the 100 ms task when due, the watchdog check, and last COM
transmit (the frames due in this tick, packed from the application's RAM outputs), always in
that order, and counts ticks in an integer. It never reads a clock: the adapter around it
decides when a tick happens (a lockstep sync frame or a wall-clock deadline), which is why a
lockstep run repeats bit for bit.

No exception escapes a tick: a task (COM transmit included) that raises puts the application
into its safe state (``app.fail_safe``) and records the failure. A software watchdog expects
the base task to kick it every tick (the application kicks only at the end of a completed 1 ms
task); if the kicks stop for ``wdg_timeout_ticks`` the application is forced into its safe
state as a real window watchdog would reset the MCU into limp-home.
"""
# fxp: tick

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from canlayer.intwidth import I32, U32_MAX
from canlayer.timebase import TICK_HZ

TASK_10MS_DIV = TICK_HZ // 100  # ticks per 10 ms
TASK_100MS_DIV = TICK_HZ // 10  # ticks per 100 ms


class App(Protocol):
    def task_1ms(self, tick: int) -> None: ...
    def task_10ms(self, tick: int) -> None: ...
    def task_100ms(self, tick: int) -> None: ...
    def fail_safe(self, tick: int, reason: int) -> None: ...


FAIL_TASK_EXCEPTION = 1
FAIL_WATCHDOG = 2


class Executive:
    """See the module docstring. ``tick_count`` is I32: a run is at most 2^31 ticks (24.8 days
    at 1 kHz; the bench limits a run to a day); the error counts saturate."""

    tick_count: I32
    wdg_timeout_ticks: I32
    wdg_counter: I32
    task_errors: I32
    wdg_trips: I32

    def __init__(self, app: App, wdg_timeout_ticks: int = 5,
                 com_tx: Callable[[int], None] | None = None) -> None:
        self.app = app
        self.com_tx = com_tx
        self.tick_count = 0
        self.wdg_timeout_ticks = wdg_timeout_ticks
        self.wdg_counter = wdg_timeout_ticks
        self._kicked = False
        self.task_errors = 0
        self.wdg_trips = 0
        # for the report (firmware.node.error_text formats it offline)
        self.last_exception: BaseException | None = None
        self.last_in_fail_safe = False  # the last exception came from fail_safe itself

    def kick(self) -> None:
        """Watchdog refresh; called by the application at the end of its base task."""
        self._kicked = True

    def skip(self, n: int) -> None:
        """``n`` timer interrupts were lost (the host did not schedule the ECU in time): the
        tick counter advances as a hardware timer does, no task runs for them, and the
        watchdog, which guards the firmware's own task, does not count them."""
        self.tick_count += n

    def tick(self) -> None:
        t = self.tick_count
        self._run(self.app.task_1ms, t)
        if t % TASK_10MS_DIV == 0:
            self._run(self.app.task_10ms, t)
        if t % TASK_100MS_DIV == 0:
            self._run(self.app.task_100ms, t)
        # A kicked tick reloads the counter; each tick without a kick counts down, so the
        # watchdog trips on the wdg_timeout_ticks-th consecutive tick without one.
        if self._kicked:
            self.wdg_counter = self.wdg_timeout_ticks
            self._kicked = False
        else:
            self.wdg_counter -= 1
        if self.wdg_counter <= 0:
            if self.wdg_trips < U32_MAX >> 1:
                self.wdg_trips += 1
            self.wdg_counter = self.wdg_timeout_ticks
            self._safe(t, FAIL_WATCHDOG)
        if self.com_tx is not None:  # last: the frames carry this tick's final outputs
            self._run(self.com_tx, t)
        self.tick_count = t + 1

    def tick_held(self, hold: Callable[[int], None]) -> None:
        """A tick with the control tasks stopped (the UDS programming session): ``hold`` keeps
        the actuator safe and kicks the watchdog; COM transmit runs as in every tick."""
        t = self.tick_count
        self._run(hold, t)
        self._kicked = False
        self.wdg_counter = self.wdg_timeout_ticks
        if self.com_tx is not None:
            self._run(self.com_tx, t)
        self.tick_count = t + 1

    def _run(self, task, t: int) -> None:  # type: ignore[no-untyped-def]
        try:
            task(t)
        except Exception as exc:  # noqa: BLE001 - the tick must never raise
            if self.task_errors < U32_MAX >> 1:
                self.task_errors += 1
            self.last_exception = exc
            self.last_in_fail_safe = False
            self._safe(t, FAIL_TASK_EXCEPTION)

    def _safe(self, t: int, reason: int) -> None:
        try:
            self.app.fail_safe(t, reason)
        except Exception as exc:  # noqa: BLE001
            self.last_exception = exc
            self.last_in_fail_safe = True
