"""Timing drivers: who decides when a tick happens, and what happens when a peer stops.

``lockstep``: the plant is the time master. It sends its frames of tick k (BENCH_SYNC last) and
waits for the ECU's tick-end frame of tick k (``HilTickEnd`` in the DBC: the throttle's
ETB_ACTUATION, accepted by E2E) before integrating; the ECU runs one tick per accepted
BENCH_SYNC. No clock decides anything, so a run repeats bit for bit and goes as fast as the two
nodes can ping-pong.

``realtime``: ECU and plant tick on absolute deadlines from one common start time (both nodes
are built and ready before it); the plant never waits for a late actuation frame (it holds the
last command, as hardware does), and neither node waits for the other's receive queue
(:class:`TxBacklog`: what a stalled peer cannot take now waits in a bounded backlog, as in a
SocketCAN receive buffer, and goes out as soon as it can; a peer that takes nothing for
``SEND_TIMEOUT_S`` has stopped reading, and ends the loop as in lockstep). A period the host
did not schedule is lost, not made up: the ECU's tick counter still advances
(``EcuNode.skip``), so every time stays plant time.

Nothing hangs. Every send has a timeout (``SEND_TIMEOUT_S``). In lockstep a silent peer is
found within ``LOCKSTEP_GUARD_S``: a plant without the ECU's tick-end frame runs
``POST_SILENCE_TICKS`` more ticks open-loop (its H-bridge's communication watchdog switches the
bridge off after 10 ms of them, as hardware would) and ends the run with an error, unless an
``ecu-stop`` fault planned the silence; an ECU without a sync frame ends with an error. A
firmware task that does not return is caught by :class:`TaskWatchdog`, a thread the task cannot
block (the hardware watchdog beside the CPU).

These drivers are the only code that reads the clock. The same functions run in a child process
(unix / socketcan transports) or in a thread (virtual transport, realtime). A virtual lockstep
run has both nodes in one thread: ``run_plant`` gives the ECU's :class:`EcuLockstep` a turn
whenever it waits for the ECU (``peer``), so a tick costs no thread switch.
"""

from __future__ import annotations

import gc
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
from can.interfaces.virtual import VirtualBus

from canlayer.framelog import FrameLog
from canlayer.timebase import TICK_NS
from canlayer.transport.unixcan import MEMBER_QUEUE_FRAMES, UnixCanBus
from firmware.node import EcuNode
from hil.run.timing import Histogram
from plant_emulator.node import PlantNode

PERIOD_NS = TICK_NS
SEND_TIMEOUT_S = 0.5  # a member that does not take a frame for this long stopped reading
LOCKSTEP_GUARD_S = 1.0  # no frame of the peer for this long: it is stopped, hung or gone
POST_SILENCE_TICKS = 20  # ticks the plant runs on after a silent ECU (comm watchdog: 10)
RECV_SLICE_S = 0.1  # waits are cut in slices so that a stop request is seen quickly
# Lockstep across processes: a node waiting for its peer's frames polls for this long before it
# blocks. The peer's work per tick is ~50-100 us, and waking a blocked process costs about as
# much again on this host (measured by `hil bench`: transport and scheduling took 160 us of a
# 240 us tick with blocking waits). Not on `virtual`: a lockstep run has both nodes in one thread
# (it never waits for the other), and two polling threads would pass the GIL only every 5 ms.
# Each empty poll yields the CPU (sched_yield: at once back when nothing else is runnable on
# the core, so an idle host pays one cheap system call a poll): on a loaded host the poller no
# longer holds a core the peer (or its wake-up) needs; 10 s of `track` on `unix` at load 3.2
# from other users went from 1.3-1.9 x to 4.5-5.7 x realtime (3 runs each, interleaved).
LOCKSTEP_POLL_NS = 300_000
# Sleep-then-spin: sleep until SPIN_NS_* before a deadline, then spin to it. The margin should
# cover the sleep's usual lateness, no more (a spinning core is taken from everyone else).
# Measured here with tools/wakeup_latency.py (1 ms periodic time.sleep to absolute deadlines,
# no spin, 20 s per case, pinned, 2-vCPU KVM guest, load average 2.3-4.1 from other users):
#   SCHED_FIFO 49 + mlockall: p50 49-64 us, p99 122-217 us, p99.9 262-1028 us, max 2-41 ms
#   SCHED_OTHER:              p50 107-110 us, p99 1.3-2.7 ms, p99.9 3.3-6.9 ms, max 10-74 ms
# (the ~50 us floor even under SCHED_FIFO is the hypervisor waking a halted vCPU; a PM QoS
# /dev/cpu_dma_latency 0 request did not lower it: p50 35-57 us). Under SCHED_FIFO 250 us
# covers the p99 on both CPUs with margin; the rest of the tail is host stalls that no margin
# covers. Under SCHED_OTHER no affordable margin covers the p99; it keeps the earlier 300 us.
SPIN_NS_FIFO = 250_000
SPIN_NS = 300_000  # SCHED_OTHER (--rt off, or SCHED_FIFO not permitted)
# A SCHED_FIFO loop that has not slept for MAX_BUSY_NS (a plant catching up a long stall, a
# node slower than real time) sleeps YIELD_NS: SCHED_OTHER tasks on its core (the runner, a
# shell) get >= 9 % of it at a 110 ms grain, instead of waiting up to 950 ms for the kernel's
# RT throttling (sched_rt_runtime_us 950000 of 1 s).
MAX_BUSY_NS = 100_000_000
YIELD_NS = 10_000_000
# With the collector off in the loop, a count of live young objects above this (they would be
# reference cycles or real growth: a tick frees what it allocates) is collected between ticks.
GC_YOUNG_LIMIT = 5_000
# Realtime sends (TxBacklog): frames that wait for a stalled peer, at most. A SocketCAN socket's
# default receive buffer (net.core.rmem_default 212992 B, ~0.9 kB per CAN frame's buffer) holds
# about 230; 256 is ~70 ms of the plant's frames (unixcan keeps one queue this deep per member
# instead, so it is its constant). While frames wait the loop's sleep is cut in slices this
# long, so that they go out soon after the peer reads again.
SEND_BACKLOG_FRAMES = MEMBER_QUEUE_FRAMES
FLUSH_SLICE_NS = 100_000
PROGRESS_EVERY_S = 0.25
# A virtual lockstep run's single thread, when neither node has a frame to take (a silent or
# stopped ECU, a rejected sync): it waits this long on the plant's bus between turns of the ECU.
PEER_IDLE_S = 0.005

Progress = Callable[[int, int], None]
StartClock = Callable[[], int]  # blocks until the run starts; returns the start time (ns)


class NodeFailure(Exception):
    """A node's loop cannot go on (one line for the user)."""


@dataclass
class LoopStats:
    """Wall-clock facts of one node's loop, in constant memory (only drivers fill these).

    The same keys for both nodes. In a realtime loop period ``k`` runs from ``t0 + k`` to
    ``t0 + k + 1`` periods; it is *missed* when its tick is not done by its end: a tick that
    ends late, and (ECU) a period the host took whole, which is skipped, never run.
    """

    wall_s: float = 0.0
    ticks: int = 0
    deadline_misses: int = 0  # missed periods, skipped ones included
    missed_periods: int = 0  # periods lost to the host: ECU ticks skipped (the plant: 0)
    max_miss_run: int = 0  # longest run of consecutive missed periods
    forced_yields: int = 0  # a SCHED_FIFO loop busy for MAX_BUSY_NS gave its core away
    tx_dropped: int = 0  # realtime: frames lost from a full TxBacklog (a peer stalled long)
    tx_backlog_max: int = 0  # realtime: most frames that waited for a peer at once
    gc_collections: int = 0  # young-generation collections between ticks (collector off)
    gc_collected: int = 0  # unreachable objects those found (reference cycles of the loop)
    periods: Histogram = field(default_factory=Histogram)  # tick start to tick start
    jitter: Histogram = field(default_factory=Histogram)  # |period - 1 ms|
    wakeup: Histogram = field(default_factory=Histogram)  # tick start minus its deadline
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
        """One tick ran: late (ended after its period) or in time."""
        if is_late:
            self._missed(1)
        else:
            self._miss_run = 0

    def skipped(self, n: int) -> None:
        """``n`` periods the host took whole (ECU): each a miss, in the current run."""
        self.missed_periods += n
        self._missed(n)

    def _missed(self, n: int) -> None:
        self.deadline_misses += n
        self._miss_run += n
        self.max_miss_run = max(self.max_miss_run, self._miss_run)

    def summary(self) -> dict:
        out: dict = {"wall_s": self.wall_s, "ticks": self.ticks,
                     "deadline_misses": self.deadline_misses,
                     "missed_periods": self.missed_periods, "max_miss_run": self.max_miss_run,
                     "forced_yields": self.forced_yields, "tx_dropped": self.tx_dropped,
                     "tx_backlog_max": self.tx_backlog_max,
                     "gc_collections": self.gc_collections, "gc_collected": self.gc_collected,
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

    def histograms(self) -> dict[str, dict[str, list]]:
        """The non-empty bins of the wake-up latency and period jitter histograms (realtime
        loops; ``hil.run.timing_plot`` draws them): ``{name: {"edges_us": upper edges,
        "counts"}}``."""
        out = {}
        for name, hist in (("wakeup", self.wakeup), ("period_jitter", self.jitter)):
            if hist.n:
                edges, counts = hist.bins_us()
                out[name] = {"edges_us": [int(e) if e == int(e) else e for e in edges],
                             "counts": counts}
        return out


@dataclass(frozen=True)
class RealtimePolicy:
    """How a realtime loop waits for its deadlines and what it keeps out of the loop (from the
    real-time means in effect: :func:`realtime_policy`)."""

    spin_ns: int = SPIN_NS
    collector_off: bool = False  # the garbage collector disabled during the loop
    busy_limit_ns: int | None = None  # SCHED_FIFO: give the core away after this long busy


def realtime_policy(fifo: bool, gc_frozen: bool) -> RealtimePolicy:
    return RealtimePolicy(spin_ns=SPIN_NS_FIFO if fifo else SPIN_NS, collector_off=gc_frozen,
                          busy_limit_ns=MAX_BUSY_NS if fifo else None)


def _sleep_until(deadline_ns: int, spin_ns: int = SPIN_NS,
                 backlog: TxBacklog | None = None) -> bool:
    """Sleep until ``spin_ns`` before ``deadline_ns``, then spin to it; True if it slept. The
    spin is bounded: it starts at most ``spin_ns`` before the deadline and ends at it. Frames
    waiting in ``backlog`` are handed over between sleeps of ``FLUSH_SLICE_NS``."""
    slept = False
    while True:
        left = deadline_ns - time.monotonic_ns()
        if left <= 0:
            return slept
        if left > spin_ns:
            sleep_ns = left - spin_ns
            if backlog is not None and backlog.flush():
                sleep_ns = min(sleep_ns, FLUSH_SLICE_NS)
            time.sleep(sleep_ns / 1e9)
            slept = True


def must_yield(now_ns: int, rested_ns: int, busy_limit_ns: int | None) -> bool:
    """A loop that last slept at ``rested_ns`` has been busy too long (SCHED_FIFO only)."""
    return busy_limit_ns is not None and now_ns - rested_ns >= busy_limit_ns


def _wake(deadline_ns: int, rt: RealtimePolicy, st: LoopStats, rested_ns: int,
          backlog: TxBacklog) -> tuple[int, int]:
    """Wait for ``deadline_ns`` (sleep, then spin; frames of ``backlog`` go out meanwhile); a
    loop busy for too long first gives its core away for ``YIELD_NS``. Returns (the tick's
    start, when the loop last slept)."""
    if _sleep_until(deadline_ns, rt.spin_ns, backlog):
        now = time.monotonic_ns()
        return now, now
    now = time.monotonic_ns()
    if must_yield(now, rested_ns, rt.busy_limit_ns):
        time.sleep(YIELD_NS / 1e9)
        st.forced_yields += 1
        now = time.monotonic_ns()
        return now, now
    return now, rested_ns


def periods_lost(late_ns: int, ticks_left: int) -> int:
    """Whole periods a tick start ``late_ns`` after its deadline lost (at most those left)."""
    return min(late_ns // PERIOD_NS, ticks_left) if late_ns >= PERIOD_NS else 0


def _collector_pause(rt: RealtimePolicy) -> bool:
    """The garbage collector off for a realtime loop; True if this turned it off."""
    if rt.collector_off and gc.isenabled():
        gc.disable()
        return True
    return False


def _collector_resume(paused: bool) -> None:
    if paused:
        gc.enable()


def _collect_young(st: LoopStats) -> None:
    """Between ticks, collector off: collect the young generation if live young objects piled
    up (reference cycles, or real growth); never in a tick."""
    if gc.get_count()[0] > GC_YOUNG_LIMIT:
        st.gc_collected += gc.collect(0)
        st.gc_collections += 1


def _send_all(bus: can.BusABC, msgs: list[can.Message]) -> None:
    """Lockstep: a node's frames of one tick, in order, each within ``SEND_TIMEOUT_S``. On
    unixcan as one burst (one datagram per member: the receiver wakes once per tick, not once
    per frame); elsewhere frame by frame."""
    if not msgs:
        return
    try:
        if isinstance(bus, UnixCanBus):
            bus.send_burst(msgs, timeout=SEND_TIMEOUT_S)
        else:
            for msg in msgs:
                bus.send(msg, timeout=SEND_TIMEOUT_S)
    except can.CanError as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        ids = " ".join(f"0x{m.arbitration_id:X}" for m in msgs)
        raise NodeFailure(f"cannot send {ids} within {SEND_TIMEOUT_S:g} s: {text}") from None


class TxBacklog:
    """Realtime sends that never wait for a peer, and lose nothing a stall of up to
    ``SEND_BACKLOG_FRAMES`` frames would not lose on a SocketCAN bus.

    On ``unixcan`` the transport queues per member (``send(msg, timeout=0)``, see
    ``MEMBER_QUEUE_FRAMES``): a frame goes at once to every member with room and waits only for
    the others, so a slow third member (a logger, ``cantools monitor``) loses its own frames
    and never the ECU's or the plant's; a full member queue drops its oldest frame for that
    member (``st.tx_dropped``), and a member that has taken nothing for ``SEND_TIMEOUT_S``
    stopped reading: NodeFailure.

    Other transports (SocketCAN: a send fails only when the interface's transmit queue is
    full): a frame the bus cannot take now waits here, in order, and is handed over by the next
    send or by the loop's sleep (``_sleep_until`` flushes every ``FLUSH_SLICE_NS`` while frames
    wait). A full backlog drops its oldest frame (``st.tx_dropped``; the receivers' E2E checks
    see the gap); nothing taken for ``SEND_TIMEOUT_S``: NodeFailure, with the transport's words.
    ``on_sent`` sees each frame when it is handed over (the plant logs it then: a dropped frame
    is not in ``frames.log``).
    """

    __slots__ = ("bus", "st", "frames", "blocked_since_ns", "on_sent", "queued")

    def __init__(self, bus: can.BusABC, st: LoopStats,
                 on_sent: Callable[[can.Message], None] | None = None) -> None:
        self.bus = bus
        self.st = st
        self.on_sent = on_sent  # each frame once it is on the bus (a dropped one never is)
        self.frames: deque[can.Message] = deque()
        self.blocked_since_ns: int | None = None
        # a transport that queues per member (unixcan): a slow member loses only its own
        # frames there, so this backlog (which holds a frame back from every member) is unused
        self.queued = isinstance(bus, UnixCanBus)

    def send(self, msg: can.Message) -> None:
        if self.queued:
            self._send_queued(msg)
            return
        if len(self.frames) >= SEND_BACKLOG_FRAMES:
            self.frames.popleft()
            self.st.tx_dropped += 1
        self.frames.append(msg)
        self.st.tx_backlog_max = max(self.st.tx_backlog_max, len(self.frames))
        self.flush()

    def _send_queued(self, msg: can.Message) -> None:
        bus: UnixCanBus = self.bus  # type: ignore[assignment]
        bus.send(msg, timeout=0.0)  # never raises for a full member: queued for it
        if self.on_sent is not None:
            self.on_sent(msg)
        self.st.tx_dropped = sum(bus.overruns.values())
        self.st.tx_backlog_max = bus.pending_max
        name = bus.stalled_member(SEND_TIMEOUT_S)
        if name is not None:
            raise NodeFailure(f"cannot send 0x{msg.arbitration_id:X}: member {name} on "
                              f"{bus.channel!r} has taken no frame for {SEND_TIMEOUT_S:g} s")

    def flush(self) -> bool:
        """Hand over what the peers take now, oldest first; never waits. True while frames
        still wait (the loop's sleep then hands them over in slices)."""
        if self.queued:
            return self.bus.flush_tx()  # type: ignore[attr-defined]
        frames = self.frames
        while frames:
            try:
                self.bus.send(frames[0], timeout=0.0)
            except can.CanError as exc:
                self._blocked(exc, frames[0])
                return True
            sent = frames.popleft()
            self.blocked_since_ns = None
            if self.on_sent is not None:
                self.on_sent(sent)
        return False

    def _blocked(self, exc: can.CanError, msg: can.Message) -> None:
        now = time.monotonic_ns()
        if self.blocked_since_ns is None:
            self.blocked_since_ns = now
        elif now - self.blocked_since_ns > SEND_TIMEOUT_S * 1e9:
            text = " ".join(str(exc).split()) or type(exc).__name__
            raise NodeFailure(f"cannot send 0x{msg.arbitration_id:X} for {SEND_TIMEOUT_S:g} s: "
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
              sent: Callable[[list[can.Message], int], None] | None = None,
              rt: RealtimePolicy | None = None,
              peer: Callable[[], bool] | None = None) -> LoopStats:
    """Run every tick of ``node``; a stall or a send failure ends it with ``st.error`` set.
    ``sent(frames, k)`` sees the frames of tick ``k`` once they are on the bus.
    Realtime: ``rt`` says how it waits (every period is run, a late one as soon as possible).
    Lockstep, ``peer``: the ECU runs in this thread (a ``virtual`` run: :meth:`EcuLockstep.turn`);
    it gets a turn whenever the plant has nothing to read, and says whether it took a frame."""
    st = LoopStats()
    n = node.n_ticks
    rt = rt or RealtimePolicy()
    t0 = start()
    t_start = time.monotonic_ns()
    rested = t_start
    deadline = t0
    paused = _collector_pause(rt) if not lockstep else False
    # realtime: a frame is logged when it goes on the bus, so one the backlog drops is not
    # in frames.log (FrameLog stamps a realtime frame with the wall clock: no tick needed)
    backlog = TxBacklog(bus, st, lambda m: log.tx(m, 0))
    poll_ns = LOCKSTEP_POLL_NS if lockstep and _polls(bus) else 0
    last_progress = t_start
    prev_start = None
    silent_left: int | None = None  # ticks left after the ECU fell silent (unplanned)
    waiting = lockstep
    bus_order = getattr(node, "bus_order", None)  # a PlantGroup: the ECUs' frames arbitrated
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
                now, rested = _wake(deadline, rt, st, rested, backlog)
                st.wakeup.add(now - deadline)
                if prev_start is not None:
                    st.period(now - prev_start)
                prev_start = now
            tx = node.tx_frames(k)
            if lockstep:
                _send_all(bus, tx)
                if sent is not None:
                    sent(tx, k)
            if bus_order is not None:
                rx_pending = bus_order(rx_pending)
            for msg, k_rx, own in rx_pending:
                log.rx(msg, k_rx, own)
            rx_pending.clear()
            if lockstep:
                for msg in tx:
                    log.tx(msg, k)
            else:
                for msg in tx:
                    backlog.send(msg)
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
                    msg = (_recv_polling(bus, min(left, RECV_SLICE_S), poll_ns) if peer is None
                           else _recv_turns(bus, min(left, PEER_IDLE_S), peer))
                    if msg is None:
                        continue
                    done = node.on_frame(msg, k)
                    rx_pending.append((msg, k, node.last_rx_own))
                    if done:
                        break
            else:
                if peer is not None:
                    peer()  # the ECU of this thread, silent but maybe not gone
                while (msg := bus.recv(timeout=0.0)) is not None:
                    node.on_frame(msg, k)
                    rx_pending.append((msg, k, node.last_rx_own))
            node.integrate(k)
            st.ticks = k + 1
            if not lockstep:
                st.late(time.monotonic_ns() > deadline + PERIOD_NS)
                if paused:
                    _collect_young(st)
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
        if not lockstep and st.ticks == n and not stop.is_set():
            # the ECU's frames of the last tick arrive after the plant's last read: one period
            # more for them, so that frames.log holds every frame of the run's ticks
            _sleep_until(t0 + n * PERIOD_NS, rt.spin_ns, backlog)
            while (msg := bus.recv(timeout=0.0)) is not None:
                node.on_frame(msg, n - 1)
                rx_pending.append((msg, n - 1, node.last_rx_own))
    except NodeFailure as exc:
        st.error = str(exc)
    finally:
        _collector_resume(paused)
        for msg, k_rx, own in (bus_order(rx_pending) if bus_order else rx_pending):
            log.rx(msg, k_rx, own)
        st.wall_s = (time.monotonic_ns() - t_start) / 1e9
    return st


# ---------------------------------------------------------------------------- ECU
def _ecu_tick(node: EcuNode, bus: can.BusABC, st: LoopStats, rx_ns: int,
              wdg: TaskWatchdog | None, backlog: TxBacklog | None = None) -> None:
    """Tick, send, and record the task cost and the loop cost (``rx_ns`` of receive work +
    tick + encode + send; time spent waiting for frames is not work and is not counted); then
    the node's probe, if any (counted in neither). Realtime: the sends go through ``backlog``
    (never wait)."""
    t0 = time.perf_counter_ns()
    if wdg is not None:
        wdg.enter(node.tick_count)
    out = node.tick()
    if wdg is not None:
        wdg.leave()
    t1 = time.perf_counter_ns()
    if backlog is not None:
        for msg in out:
            backlog.send(msg)
    else:
        _send_all(bus, out)
    st.task.add(t1 - t0)
    st.loop.add(rx_ns + time.perf_counter_ns() - t0)
    st.ticks += 1
    if node.after_tick is not None:
        node.after_tick(t1 - t0)  # a bench probe (hil.targets.EcuProbe): outside the timing


def _polls(bus: can.BusABC) -> bool:
    """Whether a lockstep wait on ``bus`` polls before it blocks (``LOCKSTEP_POLL_NS``)."""
    return not isinstance(bus, VirtualBus)


def _recv_polling(bus: can.BusABC, timeout_s: float, poll_ns: int) -> can.Message | None:
    """``bus.recv(timeout_s)``, but polling (no sleep) for the first ``poll_ns``."""
    if poll_ns:
        end = time.perf_counter_ns() + poll_ns
        while True:
            msg = bus.recv(timeout=0.0)
            if msg is not None or time.perf_counter_ns() >= end:
                break
            os.sched_yield()
        if msg is not None:
            return msg
    return bus.recv(timeout=timeout_s)


class EcuLockstep:
    """The ECU's lockstep loop, one frame at a time: one tick per accepted BENCH_SYNC,
    ``n_ticks`` in all (or until an ``ecu-stop`` fault).

    :func:`run_ecu_lockstep` blocks in :meth:`step`; a ``virtual`` run, whose two nodes share
    one thread, gives it a :meth:`turn` whenever the plant waits for it (``run_plant``'s
    ``peer``): every frame that is there, never waiting.
    """

    def __init__(self, node: EcuNode, bus: can.BusABC, stop: threading.Event, n_ticks: int,
                 wdg: TaskWatchdog | None = None) -> None:
        self.node, self.bus, self.stop, self.n_ticks, self.wdg = node, bus, stop, n_ticks, wdg
        self.st = LoopStats()
        self.poll_ns = LOCKSTEP_POLL_NS if _polls(bus) else 0
        self.ended = False
        self.rx_ns = 0
        self.t_start = time.perf_counter_ns()
        self.last_sync = time.monotonic()

    def begin(self) -> None:
        """The run starts now (the guard's clock and the loop's wall time)."""
        self.t_start = time.perf_counter_ns()
        self.last_sync = time.monotonic()

    @property
    def running(self) -> bool:
        return not (self.ended or self.stop.is_set() or self.node.stopped
                    or self.st.ticks >= self.n_ticks)

    def step(self, timeout_s: float = RECV_SLICE_S) -> bool:
        """Take one frame, waiting up to ``timeout_s`` for it; False once the loop has ended."""
        if not self.running:
            return False
        self._take(_recv_polling(self.bus, timeout_s, self.poll_ns))
        return not self.ended

    def turn(self) -> bool:
        """Take every frame there is now, never waiting; True if there was any."""
        took = False
        bus = self.bus
        while self.running:
            msg = bus.recv(timeout=0.0)
            self._take(msg)
            if msg is None:
                break
            took = True
        return took

    def _take(self, msg: can.Message | None) -> None:
        try:
            if msg is not None:
                t0 = time.perf_counter_ns()
                is_sync = self.node.on_frame(msg)
                self.rx_ns += time.perf_counter_ns() - t0
                if is_sync:
                    self.last_sync = time.monotonic()
                    _ecu_tick(self.node, self.bus, self.st, self.rx_ns, self.wdg)
                    self.rx_ns = 0
                    return
            # The guard runs on every other frame too, not only on silence: a third member's
            # stream of frames must not keep a lockstep alive whose plant has stopped.
            if time.monotonic() - self.last_sync > LOCKSTEP_GUARD_S:
                tick = self.node.tick_count
                self.st.lockstep_lost_at_tick = tick
                self.st.error = (f"no accepted BENCH_SYNC for {LOCKSTEP_GUARD_S:g} s after tick "
                                 f"{tick}: the plant is stopped or gone")
                self.ended = True
        except NodeFailure as exc:
            self.st.error = str(exc)
            self.ended = True

    def end(self) -> LoopStats:
        self.ended = True
        self.st.wall_s = (time.perf_counter_ns() - self.t_start) / 1e9
        return self.st


def _recv_turns(bus: can.BusABC, timeout_s: float, peer: Callable[[], bool]) -> can.Message | None:
    """A frame from ``bus``, giving ``peer`` (a node of this thread) turns while there is
    none; once neither has anything, wait up to ``timeout_s`` (only another thread, a third
    member of the bus, can send then)."""
    while (msg := bus.recv(timeout=0.0)) is None:
        if not peer():
            return bus.recv(timeout=timeout_s)
    return msg


def run_ecu_lockstep(node: EcuNode, bus: can.BusABC, stop: threading.Event, start: StartClock,
                     n_ticks: int, wdg: TaskWatchdog | None = None) -> LoopStats:
    """One tick per accepted BENCH_SYNC, ``n_ticks`` in all (or until an ``ecu-stop`` fault)."""
    lk = EcuLockstep(node, bus, stop, n_ticks, wdg)
    start()
    lk.begin()
    while lk.step():
        pass
    return lk.end()


def run_ecu_realtime(node: EcuNode, bus: can.BusABC, stop: threading.Event, start: StartClock,
                     n_ticks: int, wdg: TaskWatchdog | None = None,
                     rt: RealtimePolicy | None = None) -> LoopStats:
    """Tick on the deadlines ``t0 + k`` periods, ``n_ticks`` in all (the plant's length)."""
    st = LoopStats()
    rt = rt or RealtimePolicy()
    t0 = start()
    t_start = time.monotonic_ns()
    rested = t_start
    prev_start = None
    paused = _collector_pause(rt)
    backlog = TxBacklog(bus, st)
    try:
        while not stop.is_set() and not node.stopped and node.tick_count < n_ticks:
            deadline = t0 + node.tick_count * PERIOD_NS
            now, rested = _wake(deadline, rt, st, rested, backlog)
            st.wakeup.add(now - deadline)
            if prev_start is not None:
                st.period(now - prev_start)
            prev_start = now
            # The timer fired a period or more late: those ticks are lost, not made up.
            lost = periods_lost(now - deadline, n_ticks - node.tick_count)
            if lost:
                st.skipped(lost)
                node.skip(lost)
                if node.tick_count >= n_ticks:
                    break
            period_end = t0 + (node.tick_count + 1) * PERIOD_NS
            while (msg := bus.recv(timeout=0.0)) is not None:
                node.on_frame(msg)
            _ecu_tick(node, bus, st, time.monotonic_ns() - now, wdg, backlog)
            st.late(time.monotonic_ns() > period_end)
            if paused:
                _collect_young(st)
    except NodeFailure as exc:
        st.error = str(exc)
    finally:
        _collector_resume(paused)
    st.wall_s = (time.monotonic_ns() - t_start) / 1e9
    return st
