"""Timing drivers: who decides when a tick happens, and what happens when a peer stops.

``lockstep``: the plant is the time master. It sends its frames of tick k (BENCH_SYNC last) and
waits for the ECU's tick-end frame of tick k (``HilTickEnd`` in the DBC: the throttle's
ETB_ACTUATION, accepted by E2E) before integrating; the ECU runs one tick per accepted
BENCH_SYNC. No clock decides anything, so a run repeats bit for bit and goes as fast as the two
nodes can ping-pong.

``realtime``: ECU and plant tick on absolute deadlines from one common start time (both nodes
are built and ready before it); the plant never waits for a late actuation frame (it holds the
last command, as hardware does). A period the host did not schedule is lost, not made up: the
ECU's tick counter still advances (``EcuNode.skip``), so every time stays plant time.

Nothing hangs. Every send has a timeout (``SEND_TIMEOUT_S``). In lockstep a silent peer is
found within ``LOCKSTEP_GUARD_S``: a plant without the ECU's tick-end frame runs
``POST_SILENCE_TICKS`` more ticks open-loop (its H-bridge's communication watchdog switches the
bridge off after 10 ms of them, as hardware would) and ends the run with an error, unless an
``ecu-stop`` fault planned the silence; an ECU without a sync frame ends with an error. A
firmware task that does not return is caught by :class:`TaskWatchdog`, a thread the task cannot
block (the hardware watchdog beside the CPU).

These drivers are the only code that reads the clock. The same functions run in a child process
(unix / socketcan transports) or in a thread (virtual transport).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from canlayer.framelog import FrameLog
from canlayer.timebase import TICK_NS
from firmware.node import EcuNode
from hil.timing import Histogram
from plant_emulator.node import PlantNode

PERIOD_NS = TICK_NS
SEND_TIMEOUT_S = 0.5  # a member that does not take a frame for this long stopped reading
LOCKSTEP_GUARD_S = 1.0  # no frame of the peer for this long: it is stopped, hung or gone
POST_SILENCE_TICKS = 20  # ticks the plant runs on after a silent ECU (comm watchdog: 10)
RECV_SLICE_S = 0.1  # waits are cut in slices so that a stop request is seen quickly
SPIN_NS = 300_000  # sleep until this close to a deadline, then spin (time.sleep overshoots)
PROGRESS_EVERY_S = 0.25

Progress = Callable[[int, int], None]
StartClock = Callable[[], int]  # blocks until the run starts; returns the start time (ns)


class NodeFailure(Exception):
    """A node's loop cannot go on (one line for the user)."""


@dataclass
class LoopStats:
    """Wall-clock facts of one node's loop, in constant memory (only drivers fill these)."""

    wall_s: float = 0.0
    ticks: int = 0
    deadline_misses: int = 0
    missed_periods: int = 0  # periods lost to the host (ECU ticks skipped)
    max_miss_run: int = 0  # longest run of consecutive late ticks
    periods: Histogram = field(default_factory=Histogram)  # tick start to tick start
    jitter: Histogram = field(default_factory=Histogram)  # |period - 1 ms|
    wakeup: Histogram = field(default_factory=Histogram)  # lateness of the tick start
    task: Histogram = field(default_factory=Histogram)  # executive.tick() only
    loop: Histogram = field(default_factory=Histogram)  # receive + tick + encode + send
    lockstep_lost_at_tick: int | None = None
    rejected_syncs: int = 0
    error: str | None = None
    _miss_run: int = 0

    def period(self, ns: int) -> None:
        self.periods.add(ns)
        self.jitter.add(abs(ns - PERIOD_NS))

    def late(self, is_late: bool) -> None:
        if is_late:
            self.deadline_misses += 1
            self._miss_run += 1
            self.max_miss_run = max(self.max_miss_run, self._miss_run)
        else:
            self._miss_run = 0

    def summary(self) -> dict:
        out: dict = {"wall_s": self.wall_s, "ticks": self.ticks,
                     "deadline_misses": self.deadline_misses,
                     "missed_periods": self.missed_periods, "max_miss_run": self.max_miss_run,
                     "lockstep_lost_at_tick": self.lockstep_lost_at_tick, "error": self.error}
        if self.periods.n:
            out.update(self.periods.summary("period"))
            out.update(self.jitter.summary("period_jitter"))
            out.update(self.wakeup.summary("wakeup"))
        out.update(self.task.summary("task_1ms"))
        out.update(self.loop.summary("loop"))
        # the names the reports used before the histograms
        if self.task.n:
            out["task_1ms_median_us"] = out["task_1ms_p50_us"]
        if self.loop.n:
            out["loop_median_us"] = out["loop_p50_us"]
        return out


def _sleep_until(deadline_ns: int) -> None:
    while True:
        now = time.monotonic_ns()
        left = deadline_ns - now
        if left <= 0:
            return
        if left > SPIN_NS:
            time.sleep((left - SPIN_NS) / 1e9)


def _send(bus: can.BusABC, msg: can.Message) -> None:
    try:
        bus.send(msg, timeout=SEND_TIMEOUT_S)
    except can.CanError as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise NodeFailure(f"cannot send 0x{msg.arbitration_id:X} within {SEND_TIMEOUT_S:g} s: "
                          f"{text}") from None


class TaskWatchdog:
    """The ECU's hardware watchdog: a thread the firmware task cannot block.

    The driver calls ``enter(tick)`` before and ``leave()`` after each firmware tick; a tick
    still running after ``timeout_s`` trips it once: ``on_trip(tick)`` runs in the watchdog's
    thread (in a child process it writes the ECU's report and ends the process, the way a
    watchdog resets the MCU; the plant side's communication watchdog has switched the bridge
    off by then).
    """

    def __init__(self, timeout_s: float, on_trip: Callable[[int], None]) -> None:
        self.timeout_ns = int(timeout_s * 1e9)
        self.on_trip = on_trip
        self._since = 0
        self._tick = -1
        self._stop = threading.Event()
        self.tripped_at: int | None = None
        self._thread = threading.Thread(target=self._watch, name="ecu-watchdog", daemon=True)
        self._thread.start()

    def enter(self, tick: int) -> None:
        self._tick = tick
        self._since = time.monotonic_ns()

    def leave(self) -> None:
        self._since = 0

    def close(self) -> None:
        self._stop.set()

    def _watch(self) -> None:
        while not self._stop.wait(0.05):
            since = self._since
            if since and time.monotonic_ns() - since > self.timeout_ns:
                self.tripped_at = self._tick
                self.on_trip(self._tick)
                return


# ---------------------------------------------------------------------------- plant
def run_plant(node: PlantNode, bus: can.BusABC, log: FrameLog, lockstep: bool,
              stop: threading.Event, start: StartClock, progress: Progress | None = None,
              ecu_stop_tick: int | None = None,
              sent: Callable[[list[can.Message], int], None] | None = None) -> LoopStats:
    """Run every tick of ``node``; a stall or a send failure ends it with ``st.error`` set.
    ``sent(frames, k)`` sees the frames of tick ``k`` once they are on the bus."""
    st = LoopStats()
    n = node.n_ticks
    t0 = start()
    t_start = time.monotonic_ns()
    last_progress = t_start
    prev_start = None
    silent_left: int | None = None  # ticks left after the ECU fell silent (unplanned)
    waiting = lockstep
    # Frames received in tick k are logged after tick k+1's frames have been sent, so that in
    # lockstep the logging overlaps the ECU's tick instead of delaying the plant's next send.
    # Log order stays bus order: rx of tick k before tx of tick k+1.
    rx_pending: list[tuple[can.Message, int, bool]] = []  # frame, tick, the bench's own
    try:
        for k in range(n):
            if stop.is_set():
                break
            if not lockstep:
                deadline = t0 + k * PERIOD_NS
                _sleep_until(deadline)
                now = time.monotonic_ns()
                st.wakeup.add(now - deadline)
                if prev_start is not None:
                    st.period(now - prev_start)
                st.late(now - deadline > PERIOD_NS)
                prev_start = now
            tx = node.tx_frames(k)
            for msg in tx:
                _send(bus, msg)
            if sent is not None:
                sent(tx, k)
            for msg, k_rx, own in rx_pending:
                log.rx(msg, k_rx, own)
            rx_pending.clear()
            for msg in tx:
                log.tx(msg, k)
            if waiting:
                t_guard = time.monotonic() + LOCKSTEP_GUARD_S
                while not stop.is_set():
                    left = t_guard - time.monotonic()
                    if left <= 0:
                        st.lockstep_lost_at_tick = k
                        waiting = False
                        if ecu_stop_tick is None or ecu_stop_tick > k:
                            silent_left = POST_SILENCE_TICKS
                        break
                    msg = bus.recv(timeout=min(left, RECV_SLICE_S))
                    if msg is None:
                        continue
                    done = node.on_frame(msg, k)
                    rx_pending.append((msg, k, node.last_rx_own))
                    if done:
                        break
            else:
                while (msg := bus.recv(timeout=0.0)) is not None:
                    node.on_frame(msg, k)
                    rx_pending.append((msg, k, node.last_rx_own))
            node.integrate(k)
            st.ticks = k + 1
            if silent_left is not None:
                silent_left -= 1
                if silent_left <= 0:
                    st.error = (f"no accepted {node.awaited.name} from the ECU for "
                                f"{LOCKSTEP_GUARD_S:g} s at tick {st.lockstep_lost_at_tick}: the "
                                "ECU is stopped, hung or gone (lockstep lost)")
                    break
            if progress is not None:
                now = time.monotonic_ns()
                if now - last_progress > PROGRESS_EVERY_S * 1e9 or k + 1 == n:
                    last_progress = now
                    progress(k + 1, n)
    except NodeFailure as exc:
        st.error = str(exc)
    finally:
        for msg, k_rx, own in rx_pending:
            log.rx(msg, k_rx, own)
        st.wall_s = (time.monotonic_ns() - t_start) / 1e9
    return st


# ---------------------------------------------------------------------------- ECU
def _ecu_tick(node: EcuNode, bus: can.BusABC, st: LoopStats, rx_ns: int,
              wdg: TaskWatchdog | None) -> None:
    """Tick, send, and record the task cost and the loop cost (``rx_ns`` of receive work +
    tick + encode + send; time spent waiting for frames is not work and is not counted)."""
    t0 = time.perf_counter_ns()
    if wdg is not None:
        wdg.enter(node.tick_count)
    out = node.tick()
    if wdg is not None:
        wdg.leave()
    t1 = time.perf_counter_ns()
    for msg in out:
        _send(bus, msg)
    st.task.add(t1 - t0)
    st.loop.add(rx_ns + time.perf_counter_ns() - t0)
    st.ticks += 1


def run_ecu_lockstep(node: EcuNode, bus: can.BusABC, stop: threading.Event, start: StartClock,
                     n_ticks: int, wdg: TaskWatchdog | None = None) -> LoopStats:
    """One tick per accepted BENCH_SYNC, ``n_ticks`` in all (or until an ``ecu-stop`` fault)."""
    st = LoopStats()
    start()
    t_start = time.perf_counter_ns()
    rx_ns = 0
    last_sync = time.monotonic()
    try:
        while not stop.is_set() and not node.stopped and st.ticks < n_ticks:
            msg = bus.recv(timeout=RECV_SLICE_S)
            if msg is not None:
                t0 = time.perf_counter_ns()
                is_sync = node.on_frame(msg)
                rx_ns += time.perf_counter_ns() - t0
                if is_sync:
                    last_sync = time.monotonic()
                    _ecu_tick(node, bus, st, rx_ns, wdg)
                    rx_ns = 0
                    continue
            # The guard runs on every other frame too, not only on silence: a third member's
            # stream of frames must not keep a lockstep alive whose plant has stopped.
            if time.monotonic() - last_sync > LOCKSTEP_GUARD_S:
                st.lockstep_lost_at_tick = node.tick_count
                st.error = (f"no accepted BENCH_SYNC for {LOCKSTEP_GUARD_S:g} s after tick "
                            f"{node.tick_count}: the plant is stopped or gone")
                break
    except NodeFailure as exc:
        st.error = str(exc)
    st.wall_s = (time.perf_counter_ns() - t_start) / 1e9
    return st


def run_ecu_realtime(node: EcuNode, bus: can.BusABC, stop: threading.Event, start: StartClock,
                     n_ticks: int, wdg: TaskWatchdog | None = None) -> LoopStats:
    """Tick on the deadlines ``t0 + k`` periods, ``n_ticks`` in all (the plant's length)."""
    st = LoopStats()
    t0 = start()
    t_start = time.monotonic_ns()
    prev_start = None
    try:
        while not stop.is_set() and not node.stopped and node.tick_count < n_ticks:
            k = node.tick_count
            deadline = t0 + k * PERIOD_NS
            _sleep_until(deadline)
            now = time.monotonic_ns()
            st.wakeup.add(now - deadline)
            if prev_start is not None:
                st.period(now - prev_start)
            prev_start = now
            late = now - deadline
            if late >= PERIOD_NS:
                # The timer fired a period or more late: those ticks are lost, not made up.
                missed = min(late // PERIOD_NS, n_ticks - k)
                st.missed_periods += missed
                node.skip(missed)
                if node.tick_count >= n_ticks:
                    break
            while (msg := bus.recv(timeout=0.0)) is not None:
                node.on_frame(msg)
            _ecu_tick(node, bus, st, time.monotonic_ns() - now, wdg)
            st.late(time.monotonic_ns() > deadline + PERIOD_NS or late >= PERIOD_NS)
    except NodeFailure as exc:
        st.error = str(exc)
    st.wall_s = (time.monotonic_ns() - t_start) / 1e9
    return st
