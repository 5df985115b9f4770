"""The firmware executive (firmware/common/executive.py): task order, fault containment, watchdog.

Fake applications record every call; the last test uses the real ETB application through
``make_ecu`` and makes a control block raise in RUN.
"""

from __future__ import annotations

import math

import can
import pytest

import firmware.etb.app as etb_app
from firmware.common.executive import (
    FAIL_TASK_EXCEPTION,
    FAIL_WATCHDOG,
    TASK_10MS_DIV,
    TASK_100MS_DIV,
    Executive,
)
from firmware.ecu_node import EcuNode, make_ecu
from firmware.etb.app import DTC_INTERNAL, DTC_WATCHDOG, STATE_LIMP, STATE_RUN
from hil.frames import EtbFrames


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
    assert ex.last_error == "RuntimeError: boom at 7"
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
    assert ex.last_error == "fail_safe raised ValueError: safe state broken"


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


# --------------------------------------------------------------------------- real ETB app
class Bench:
    """Hand-made, E2E-protected frames into a real ECU."""

    def __init__(self) -> None:
        self.f = EtbFrames()
        self.node: EcuNode = make_ecu(self.f)
        self.ctr = {"s": 0, "d": 0, "a": 0}

    def _send(self, codec, values: tuple[int, ...], key: str) -> None:  # type: ignore[no-untyped-def]
        data = codec.encode_protected(values, self.ctr[key])
        self.ctr[key] = (self.ctr[key] + 1) & 0x0F
        self.node.on_frame(can.Message(arbitration_id=codec.frame_id, data=data,
                                       is_extended_id=False))

    def step(self, pos_pct: float, demand_pct: float) -> list[can.Message]:
        t = self.node.tick_count
        tps1 = math.floor(409.5 + 32.76 * pos_pct + 0.5)
        tps2 = math.floor(3685.5 - 32.76 * pos_pct + 0.5)
        self._send(self.f.ETB_SENSORS, (0, 0, tps1, tps2, 0), "s")
        self._send(self.f.THROTTLE_DEMAND, (0, 0, round(demand_pct * 256)), "d")
        if t % 10 == 0:
            self._send(self.f.PLANT_AUX, (0, 0, 13 * 256 + 128), "a")
        return self.node.tick()

    def actuation(self, out: list[can.Message]) -> dict[str, int]:
        assert out[-1].arbitration_id == self.f.ETB_ACTUATION.frame_id
        return self.f.ETB_ACTUATION.decode_dict(out[-1].data)


def test_raising_block_in_run_leads_to_limp_with_internal_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    b = Bench()
    for _ in range(40):
        out = b.step(20.0, 40.0)
    app = b.node.app
    assert app.state == STATE_RUN
    assert b.actuation(out)["HBridgeEnable"] == 1 and app.duty_q15 != 0

    def boom(*args: object) -> int:
        raise ZeroDivisionError("pid exploded")

    monkeypatch.setattr(etb_app, "pid_step", boom)
    t_fail = b.node.tick_count
    out = b.step(20.0, 40.0)
    act = b.actuation(out)
    assert app.state == STATE_LIMP
    assert app.limp_tick == t_fail
    assert app.dtc.is_set(DTC_INTERNAL)
    assert app.dtc.records[DTC_INTERNAL].first_tick == t_fail
    assert not app.dtc.is_set(DTC_WATCHDOG)
    assert act["Duty"] == 0 and act["HBridgeEnable"] == 0
    assert b.node.executive.task_errors == 1
    assert b.node.executive.last_error == "ZeroDivisionError: pid exploded"
    # LIMP latches; no further block call, so no further error; outputs stay off
    monkeypatch.undo()
    for _ in range(30):
        act = b.actuation(b.step(20.0, 40.0))
        assert act["Duty"] == 0 and act["HBridgeEnable"] == 0
    assert app.state == STATE_LIMP
    assert b.node.executive.task_errors == 1 and b.node.executive.wdg_trips == 0
