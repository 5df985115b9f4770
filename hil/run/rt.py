"""Real-time means of a realtime run's node processes (``--rt auto``, the default; ``--rt off``).

Each node process (ECU, plant) applies them to itself once its node is built and before it
says READY (``hil.run.node_process``), so the runner's GO starts a loop already in place:

* **CPU affinity** (with SCHED_FIFO only): the ECU on the highest CPU the run may use, the
  plant on the next one, so the two never share a core; the runner (and its 50 ms heartbeat
  reading) keeps every CPU and stays SCHED_OTHER. With one CPU there is nothing to separate,
  and without SCHED_FIFO a pinned process could not leave a busy CPU: not pinned.
* **mlockall(MCL_CURRENT | MCL_FUTURE)**: no page of the process is paged out or faulted in
  from disk during the loop. Applied after every import and the node's construction (the pages
  exist by then).
* **The garbage collector out of the loop**: ``gc.collect(); gc.freeze()`` here (the start-up
  heap moves to the permanent generation: no later collection walks it), and the drivers
  disable the collector during the loop (``hil.run.drivers``). Measured: a realtime tick creates
  no reference cycle (``tests/platform/test_realtime_mechanics.py`` runs ticks with the
  collector off and finds 0 unreachable objects after them), so reference counting alone frees
  each tick's frames and messages; a guard in the drivers still collects the young generation
  between ticks should the count of live young objects ever grow past a bound.
* **SCHED_FIFO at ``FIFO_PRIORITY``** (49) for the loop thread. 49 is just below the kernel's
  threaded interrupt handlers (SCHED_FIFO 50 by default, ``irq/*`` threads): a CAN
  controller's or a timer's interrupt thread preempts the loop and is never held up by its
  spin; and it is above every SCHED_OTHER task, so a loaded host no longer delays the tick. 50
  would tie with the interrupt threads, and SCHED_FIFO does not preempt at equal priority.
  Other threads of the process (the ECU's task watchdog) run at ``HELPER_PRIORITY`` (50) on the
  same CPU: a watchdog must be able to preempt the task it watches, which may be stuck at 49.

A means that the host does not permit (no root or CAP_SYS_NICE for SCHED_FIFO, RLIMIT_MEMLOCK
for mlockall, one CPU or no SCHED_FIFO for affinity) is skipped and named, with the reason, in
:attr:`RtMeans.unavailable`; the runner prints one ``note:`` line for all of them
(:func:`fallback_note`) and ``metrics.json`` records what was in effect (``rt_means``).

A SCHED_FIFO loop cannot take the machine: it sleeps most of each period (its spin is bounded
by the drivers' spin margin), a loop that has not slept for ``drivers.MAX_BUSY_NS`` gives its
core away, and the kernel's RT throttling (``sched_rt_runtime_us``) leaves SCHED_OTHER tasks
5 % of every second on top.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import threading
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field

RT_MODES = ("auto", "off")  # auto: every means the host permits; off: none (plain SCHED_OTHER)
FIFO_PRIORITY = 49  # below the kernel's threaded IRQ handlers (50): see the module's text
HELPER_PRIORITY = FIFO_PRIORITY + 1  # the ECU's task watchdog preempts a stuck task
MCL_CURRENT = 1  # <sys/mman.h>
MCL_FUTURE = 2
ROLE_CPU_RANK = {"ecu": 0, "plant": 1}  # 0: the highest allowed CPU, 1: the next one down
# Pinned without SCHED_FIFO, a process cannot move off a CPU that something else holds. Measured
# here (load 7, a nested VM busy on CPU 0): the pinned SCHED_OTHER plant stalled 0.5-0.9 s and
# the runs failed; unpinned SCHED_OTHER runs at the same load stalled at most 10-180 ms.
UNPINNED_WITHOUT_FIFO = ("not pinned without SCHED_FIFO (a pinned SCHED_OTHER process cannot "
                         "leave a busy CPU)")


@dataclass
class RtMeans:
    """The real-time means in effect in one node process (the defaults: none)."""

    sched: str = "SCHED_OTHER"
    cpu: int | None = None  # the one CPU the process is pinned to; None: not pinned
    mlockall: bool = False
    gc: str = "on"  # "frozen": start-up heap frozen and collector off in the loop
    unavailable: dict[str, str] = field(default_factory=dict)  # asked for, not permitted: why

    @property
    def fifo(self) -> bool:
        return self.sched.startswith("SCHED_FIFO")

    @property
    def gc_frozen(self) -> bool:
        return self.gc == "frozen"

    def as_dict(self) -> dict:
        return asdict(self)


def cpu_for(role: str, allowed: Iterable[int]) -> int | None:
    """The CPU ``role`` is pinned to: ECU on the highest allowed CPU, plant on the next one;
    None when the CPUs are too few to keep the two apart."""
    cpus = sorted(allowed, reverse=True)
    rank = ROLE_CPU_RANK[role]
    if len(cpus) < len(ROLE_CPU_RANK):
        return None
    return cpus[rank]


def _why(exc: OSError, hint: str) -> str:
    text = exc.strerror or os.strerror(exc.errno or 0)
    return f"{text} ({hint})" if exc.errno in (errno.EPERM, errno.ENOMEM, errno.EINVAL) else text


def set_fifo(priority: int, tid: int = 0) -> str | None:
    """SCHED_FIFO ``priority`` for thread ``tid`` (0: the calling thread); the reason if not."""
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return _why(exc, f"needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority}")
    return None


def pin(cpu: int, tid: int = 0) -> str | None:
    """Pin thread ``tid`` (0: the calling thread) to ``cpu``; the reason if not."""
    try:
        os.sched_setaffinity(tid, {cpu})
    except OSError as exc:
        return _why(exc, f"CPU {cpu} not usable here")
    return None


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE); the reason if not."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:  # no libc with mlockall (not Linux)
        return f"mlockall not available: {exc}"
    if rc != 0:
        err = ctypes.get_errno()
        return _why(OSError(err, os.strerror(err)), "needs root, CAP_IPC_LOCK or a "
                    "larger RLIMIT_MEMLOCK")
    return None


def freeze_gc() -> None:
    """Collect once, then move every object of the start-up heap to the permanent generation:
    a collection (if one ever runs) walks only what the loop created."""
    gc.collect()
    gc.freeze()


def _helper_tids() -> list[int]:
    """Native ids of this process's other Python threads (the ECU's task watchdog)."""
    main = threading.main_thread()
    return [t.native_id for t in threading.enumerate()
            if t is not main and t.native_id is not None]


def apply(role: str, allowed: Iterable[int] | None = None) -> RtMeans:
    """Apply every real-time means the host permits to this process (call it from the main
    thread, once the node is built and before the loop); returns what is in effect."""
    means = RtMeans()
    helpers = _helper_tids()
    why = lock_memory()
    if why:
        means.unavailable["mlockall"] = why
    else:
        means.mlockall = True
    freeze_gc()
    means.gc = "frozen"
    why = set_fifo(FIFO_PRIORITY)
    if why:
        means.unavailable["sched"] = f"SCHED_FIFO {FIFO_PRIORITY}: {why}"
        means.unavailable["cpu"] = UNPINNED_WITHOUT_FIFO
        return means
    for t in helpers:
        set_fifo(HELPER_PRIORITY, t)  # permitted for the thread, so for these too
    means.sched = f"SCHED_FIFO {FIFO_PRIORITY}"
    cpus = os.sched_getaffinity(0) if allowed is None else set(allowed)
    cpu = cpu_for(role, cpus)
    if cpu is None:
        means.unavailable["cpu"] = (f"{len(cpus)} CPU(s) allowed: the ECU and the plant "
                                    "cannot have one each")
        return means
    why = pin(cpu) or next(filter(None, (pin(cpu, t) for t in helpers)), None)
    if why:
        means.unavailable["cpu"] = why
    else:
        means.cpu = cpu
    return means


def fallback_note(means_by_role: Mapping[str, Mapping | None]) -> str | None:
    """One line naming every means that a node process could not have, and why (None: all in
    effect, or none asked for). A reason both processes share is named once."""
    reasons: dict[tuple[str, str], list[str]] = {}
    for role, means in means_by_role.items():
        for what, why in ((means or {}).get("unavailable") or {}).items():
            reasons.setdefault((what, why), []).append(role)
    if not reasons:
        return None
    parts = []
    for (what, why), roles in reasons.items():
        who = "" if len(roles) == len(means_by_role) else f"{'+'.join(roles)} "
        parts.append(f"{who}{what}: {why}")
    return ("real-time means unavailable, running without them: " + "; ".join(parts)
            + " (--rt off runs without any)")
