"""Wake-up latency of a 1 ms periodic sleep on this host, cyclictest style, as JSON.

Why: the realtime drivers sleep until a little before each absolute deadline and spin the rest
(``hil/run/drivers.py``, ``SPIN_NS_*``). The spin margin should cover the sleep's usual lateness
and no more (every microsecond of spin is a microsecond of a core taken from everyone else).
This measures that lateness: for ``--seconds`` of 1 ms periods it sleeps *without* spinning to
each absolute deadline ``t0 + k * 1 ms`` and records ``wake - deadline``:

    python tools/wakeup_latency.py --policy fifo --cpu 1 --seconds 30 --sleeper time.sleep
    python tools/wakeup_latency.py --policy other --sleeper clock_nanosleep

``time.sleep`` (relative; CPython 3.11 turns it into an absolute ``clock_nanosleep`` itself)
and a direct ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through ctypes can be
compared. ``--policy fifo`` runs at ``hil.run.rt.FIFO_PRIORITY`` with ``mlockall``, as a node does.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.run.rt import FIFO_PRIORITY, lock_memory, set_fifo  # noqa: E402
from hil.run.timing import Histogram  # noqa: E402

PERIOD_NS = 1_000_000
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _abs_sleeper():  # type: ignore[no-untyped-def]
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    ts = _Timespec()

    def sleep_until(deadline_ns: int) -> None:
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ctypes.byref(ts), None)

    return sleep_until


def _rel_sleeper():  # type: ignore[no-untyped-def]
    def sleep_until(deadline_ns: int) -> None:
        left = deadline_ns - time.monotonic_ns()
        if left > 0:
            time.sleep(left / 1e9)

    return sleep_until


def measure(seconds: float, sleeper: str) -> Histogram:
    sleep_until = _abs_sleeper() if sleeper == "clock_nanosleep" else _rel_sleeper()
    hist = Histogram()
    t0 = time.monotonic_ns() + PERIOD_NS
    for k in range(int(seconds * 1000)):
        deadline = t0 + k * PERIOD_NS
        now = time.monotonic_ns()
        if now < deadline:  # a period already past (the host took it) is not a wake-up
            sleep_until(deadline)
            hist.add(time.monotonic_ns() - deadline)
    return hist


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", choices=("fifo", "other"), default="fifo")
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--sleeper", choices=("time.sleep", "clock_nanosleep"), default="time.sleep")
    args = ap.parse_args()
    notes = []
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    if args.policy == "fifo":
        for why in (set_fifo(FIFO_PRIORITY), lock_memory()):
            if why:
                notes.append(why)
    hist = measure(args.seconds, args.sleeper)
    out = {"policy": args.policy, "cpu": args.cpu, "sleeper": args.sleeper,
           "seconds": args.seconds, "load_average": os.getloadavg(), "notes": notes,
           **hist.summary("wakeup")}
    above = {f"over_{us}us": sum(c for e, c in zip(*hist.bins_us(), strict=True) if e > us)
             for us in (50, 100, 200, 300)}
    out.update(above)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
