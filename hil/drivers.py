"""Timing drivers: who decides when a tick happens.

``lockstep``: the plant is the time master. It sends its frames of tick k (BENCH_SYNC last) and
waits for the ECU's tick-end frame of tick k (``HilTickEnd`` in the DBC: the throttle's
ETB_ACTUATION) before integrating; the ECU runs one tick per
BENCH_SYNC. No clock decides anything, so a run repeats bit for bit and goes as fast as the
two processes can ping-pong.

``realtime``: ECU and plant each tick on absolute 1 ms wall-clock deadlines; the plant never
waits for a late actuation frame (it holds the last command, as hardware does). These drivers
are the only code that reads the clock; they report deadline misses and period jitter.

The same driver functions run in a child process (unix / socketcan transports) or in a thread
(virtual transport, where both nodes share one process).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from canlayer.framelog import FrameLog
from canlayer.timebase import TICK_NS
from firmware.node import EcuNode
from plant_emulator.node import PlantNode

PERIOD_NS = TICK_NS
LOCKSTEP_GUARD_S = 2.0  # a lockstep ECU that stays silent this long is considered stopped
SPIN_NS = 300_000  # sleep until this close to a deadline, then spin (time.sleep overshoots)

Progress = Callable[[int, int], None]


@dataclass
class LoopStats:
    """Wall-clock facts of one node's loop (only drivers fill these)."""

    wall_s: float = 0.0
    ticks: int = 0
    deadline_misses: int = 0
    periods_ns: list[int] = field(default_factory=list)
    task_ns: list[int] = field(default_factory=list)  # executive.tick() only
    loop_ns: list[int] = field(default_factory=list)  # receive + decode + tick + encode + send
    ecu_silent_at_tick: int | None = None

    def summary(self) -> dict:
        out: dict = {"wall_s": self.wall_s, "ticks": self.ticks,
                     "deadline_misses": self.deadline_misses,
                     "ecu_silent_at_tick": self.ecu_silent_at_tick}
        if self.periods_ns:
            jitter = np.abs(np.asarray(self.periods_ns, dtype=np.float64) - PERIOD_NS) / 1e3
            out.update(period_jitter_p50_us=float(np.percentile(jitter, 50)),
                       period_jitter_p99_us=float(np.percentile(jitter, 99)),
                       period_jitter_max_us=float(jitter.max()))
        for name, arr in (("task_1ms", self.task_ns), ("loop", self.loop_ns)):
            if arr:
                a = np.asarray(arr, dtype=np.float64) / 1e3
                out[f"{name}_median_us"] = float(np.median(a))
                out[f"{name}_p99_us"] = float(np.percentile(a, 99))
        return out


def _sleep_until(deadline_ns: int) -> None:
    while True:
        now = time.perf_counter_ns()
        left = deadline_ns - now
        if left <= 0:
            return
        if left > SPIN_NS:
            time.sleep((left - SPIN_NS) / 1e9)


# ---------------------------------------------------------------------------- plant
def run_plant(node: PlantNode, bus: can.BusABC, log: FrameLog, lockstep: bool,
              stop: threading.Event, progress: Progress | None = None) -> LoopStats:
    st = LoopStats()
    t_start = time.perf_counter_ns()
    n = node.n_ticks
    every = max(1, n // 10)
    ecu_silent = False
    deadline = t_start
    prev_start = None
    # Frames received in tick k are logged after tick k+1's frames have been sent, so that in
    # lockstep the logging overlaps the ECU's tick instead of delaying the plant's next send.
    # Log order stays bus order: rx of tick k before tx of tick k+1.
    rx_pending: list[tuple[can.Message, int]] = []
    for k in range(n):
        if stop.is_set():
            break
        if not lockstep:
            deadline += PERIOD_NS
            _sleep_until(deadline)
            now = time.perf_counter_ns()
            if prev_start is not None:
                st.periods_ns.append(now - prev_start)
            if now - deadline > PERIOD_NS:
                st.deadline_misses += 1
            prev_start = now
        tx = node.tx_frames(k)
        for msg in tx:
            bus.send(msg)
        for msg, k_rx in rx_pending:
            log.rx(msg, k_rx)
        rx_pending.clear()
        for msg in tx:
            log.tx(msg, k)
        if lockstep and not ecu_silent:
            t_guard = time.monotonic() + LOCKSTEP_GUARD_S
            while True:
                msg = bus.recv(timeout=max(0.0, t_guard - time.monotonic()))
                if msg is None:
                    if stop.is_set():
                        break
                    ecu_silent = True
                    st.ecu_silent_at_tick = k
                    break
                rx_pending.append((msg, k))
                if node.on_frame(msg, k):
                    break
        else:
            while (msg := bus.recv(timeout=0.0)) is not None:
                rx_pending.append((msg, k))
                node.on_frame(msg, k)
        node.integrate(k)
        st.ticks = k + 1
        if progress is not None and (k + 1) % every == 0:
            progress(k + 1, n)
    for msg, k_rx in rx_pending:
        log.rx(msg, k_rx)
    st.wall_s = (time.perf_counter_ns() - t_start) / 1e9
    return st


# ---------------------------------------------------------------------------- ECU
def _ecu_tick(node: EcuNode, bus: can.BusABC, st: LoopStats, rx_ns: int) -> None:
    """Tick, send, and record the task cost and the loop cost (``rx_ns`` of receive work +
    tick + encode + send; time spent waiting for frames is not work and is not counted)."""
    t0 = time.perf_counter_ns()
    out = node.tick()
    t1 = time.perf_counter_ns()
    for msg in out:
        bus.send(msg)
    st.task_ns.append(t1 - t0)
    st.loop_ns.append(rx_ns + time.perf_counter_ns() - t0)
    st.ticks += 1


def run_ecu_lockstep(node: EcuNode, bus: can.BusABC, stop: threading.Event) -> LoopStats:
    st = LoopStats()
    t_start = time.perf_counter_ns()
    rx_ns = 0
    while not stop.is_set() and not node.stopped:
        msg = bus.recv(timeout=0.1)
        if msg is None:
            continue
        t0 = time.perf_counter_ns()
        is_sync = node.on_frame(msg)
        rx_ns += time.perf_counter_ns() - t0
        if is_sync:
            _ecu_tick(node, bus, st, rx_ns)
            rx_ns = 0
    st.wall_s = (time.perf_counter_ns() - t_start) / 1e9
    return st


def run_ecu_realtime(node: EcuNode, bus: can.BusABC, stop: threading.Event,
                     n_ticks: int | None = None) -> LoopStats:
    st = LoopStats()
    t_start = time.perf_counter_ns()
    deadline = t_start
    prev_start = None
    while not stop.is_set() and not node.stopped:
        if n_ticks is not None and st.ticks >= n_ticks:
            break
        deadline += PERIOD_NS
        _sleep_until(deadline)
        now = time.perf_counter_ns()
        if prev_start is not None:
            st.periods_ns.append(now - prev_start)
        prev_start = now
        late = now - deadline
        if late > PERIOD_NS:
            # The timer fired more than one period late: those ticks are lost, not made up.
            missed = late // PERIOD_NS
            st.deadline_misses += int(missed)
            deadline += missed * PERIOD_NS
        while (msg := bus.recv(timeout=0.0)) is not None:
            node.on_frame(msg)
        _ecu_tick(node, bus, st, time.perf_counter_ns() - now)
        if time.perf_counter_ns() > deadline + PERIOD_NS:
            st.deadline_misses += 1
    st.wall_s = (time.perf_counter_ns() - t_start) / 1e9
    return st
