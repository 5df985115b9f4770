"""The firmware executive (firmware/common/executive.py): task order, fault containment, watchdog,
COM transmit last. Fake applications record every call (the ETB's reaction to a raising block is
in tests/etb/test_etb_app.py)."""

from __future__ import annotations

import pytest

from firmware.common.executive import (
    FAIL_TASK_EXCEPTION,
    FAIL_WATCHDOG,
    TASK_10MS_DIV,
    TASK_100MS_DIV,
    Executive,
)
from firmware.node import error_text


class RecordingApp:
    """Records ``(task, tick)``; kicks the watchdog at the end of ``task_1ms`` like the ETB app."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int]] = []
        self.safe: list[tuple[int, int]] = []
        self.executive: Executive | None = None
        self.kick_until: int | None = None  # stop kicking after this tick
        self.raise_from: int | None = None  # task_1ms raises from this tick on

    def task_1ms(self, tick: int) -> None:
        self.calls.append(("1ms", tick))
        if self.raise_from is not None and tick >= self.raise_from:
            raise RuntimeError(f"boom at {tick}")
        if self.executive is not None and (self.kick_until is None or tick <= self.kick_until):
            self.executive.kick()

    def task_10ms(self, tick: int) -> None:
        self.calls.append(("10ms", tick))

    def task_100ms(self, tick: int) -> None:
        self.calls.append(("100ms", tick))

    def fail_safe(self, tick: int, reason: int) -> None:
        self.safe.append((tick, reason))


def make(app: RecordingApp, timeout: int = 5) -> Executive:
    ex = Executive(app, wdg_timeout_ticks=timeout)
    app.executive = ex
    return ex


def test_tasks_run_in_fixed_order() -> None:
    app = RecordingApp()
    ex = make(app)
    n = 321
    for _ in range(n):
        ex.tick()
    expected: list[tuple[str, int]] = []
    for t in range(n):
        expected.append(("1ms", t))
        if t % 10 == 0:
            expected.append(("10ms", t))
        if t % 100 == 0:
            expected.append(("100ms", t))
    assert app.calls == expected
    assert (TASK_10MS_DIV, TASK_100MS_DIV) == (10, 100)
    assert ex.tick_count == n
    assert app.safe == [] and ex.task_errors == 0 and ex.wdg_trips == 0


def test_raising_task_never_escapes_and_calls_fail_safe() -> None:
    app = RecordingApp()
    app.raise_from = 7
    ex = make(app)
    for _ in range(7):
        ex.tick()
    assert app.safe == []
    ex.tick()  # tick 7: task_1ms raises, must not escape
    assert ex.task_errors == 1
    assert app.safe == [(7, FAIL_TASK_EXCEPTION)]
    assert error_text(ex) == "RuntimeError: boom at 7"
    # the 10 ms / 100 ms tasks of a tick still run after the 1 ms task failed
    for _ in range(4):
        ex.tick()  # ticks 8..11
    assert ("10ms", 10) in app.calls
    assert ex.task_errors == 5
    assert ex.tick_count == 12


def test_fail_safe_that_raises_is_contained() -> None:
    class Worse(RecordingApp):
        def fail_safe(self, tick: int, reason: int) -> None:
            raise ValueError("safe state broken")

    app = Worse()
    app.raise_from = 0
    ex = make(app)
    ex.tick()
    ex.tick()
    assert ex.task_errors == 2
    assert error_text(ex) == "fail_safe raised ValueError: safe state broken"


@pytest.mark.parametrize("timeout", [3, 5, 12])
def test_watchdog_trips_when_kicks_stop(timeout: int) -> None:
    app = RecordingApp()
    last_kick = 20
    app.kick_until = last_kick
    ex = make(app, timeout)
    trips: list[int] = []
    for t in range(120):
        before = ex.wdg_trips
        ex.tick()
        if ex.wdg_trips != before:
            trips.append(t)
    assert trips, "watchdog never tripped"
    assert all(t > last_kick for t in trips)
    # trips on the timeout-th consecutive tick without a kick
    assert trips[0] - last_kick == timeout
    # keeps tripping every `timeout` ticks while the kicks stay away
    assert all(b - a == timeout for a, b in zip(trips, trips[1:], strict=False))
    assert app.safe == [(t, FAIL_WATCHDOG) for t in trips]
    assert ex.wdg_trips == len(trips) and ex.task_errors == 0


def test_watchdog_quiet_while_kicked() -> None:
    app = RecordingApp()
    ex = make(app, 2)
    for _ in range(500):
        ex.tick()
    assert ex.wdg_trips == 0 and app.safe == []


def test_raising_task_also_starves_the_watchdog() -> None:
    app = RecordingApp()
    app.raise_from = 30  # raises before it kicks
    ex = make(app, 5)
    for _ in range(40):
        ex.tick()
    reasons = [r for _, r in app.safe]
    assert reasons.count(FAIL_TASK_EXCEPTION) == 10
    assert FAIL_WATCHDOG in reasons
    assert min(t for t, r in app.safe if r == FAIL_WATCHDOG) == 34  # last kick at 29


def test_com_tx_runs_last_after_the_watchdog_with_the_final_outputs() -> None:
    class Logged(RecordingApp):
        def fail_safe(self, tick: int, reason: int) -> None:
            super().fail_safe(tick, reason)
            self.calls.append(("safe", tick))

    app = Logged()
    app.kick_until = 2
    ex = Executive(app, wdg_timeout_ticks=3, com_tx=lambda t: app.calls.append(("tx", t)))
    app.executive = ex
    for _ in range(6):
        ex.tick()
    assert [c for c in app.calls if c[0] == "tx"] == [("tx", t) for t in range(6)]
    assert app.calls[:3] == [("1ms", 0), ("10ms", 0), ("100ms", 0)]
    assert app.calls[3] == ("tx", 0)  # after every task of the tick
    # kicks stop after tick 2: the watchdog trips in tick 5, before that tick's frames go out
    assert app.calls.index(("safe", 5)) < app.calls.index(("tx", 5))


def test_raising_com_tx_is_contained() -> None:
    app = RecordingApp()

    def com_tx(t: int) -> None:
        raise ValueError("pack failed")

    ex = Executive(app, com_tx=com_tx)
    app.executive = ex
    ex.tick()
    assert ex.task_errors == 1 and error_text(ex) == "ValueError: pack failed"
    assert (0, FAIL_TASK_EXCEPTION) in app.safe
