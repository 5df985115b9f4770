"""The host's own timing floor: what a realtime node could at best get from this machine.

A realtime run's misses are the node's or the host's. To tell them apart, ``host_floor`` runs a
bare 1 ms loop (no bus, no firmware, no plant: sleep, then spin to each absolute deadline, as
the realtime drivers wait) in one process per node role, each with the same real-time means a
node applies to itself (:func:`hil.run.rt.apply`: SCHED_FIFO, the role's CPU, mlockall, the
collector frozen), both over the same seconds. Per role it reports how late the loop woke
(after its spin), the stalls longer than ``STALL_NS`` and the periods it lost outright (woken
a whole period or more late); and ``coincident_stalls``: the ECU CPU's stalls that overlap one
on the plant's CPU. A stall on both CPUs at once is not one process preempting another on a
core: pinning and priorities cannot move it, it is the machine (on a VM guest: the hypervisor
descheduling the guest).

    hil bench --only host-floor --realtime-duration 60
    python -m hil.bench.hostfloor --seconds 10          (JSON; the same, without the bench)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from hil.run.drivers import _sleep_until, realtime_policy
from hil.run.processes import child_setup
from hil.run.timing import Histogram

PERIOD_NS = 1_000_000
STALL_NS = 500_000  # issue 7's bound on the period jitter's maximum
MAX_STALLS = 20_000  # stall records kept per role (counts go on beyond)
START_DELAY_NS = 2_000_000_000  # the children import and apply their means before t0
ROLES = ("ecu", "plant")


def probe(seconds: float, t0_ns: int, spin_ns: int) -> dict:
    """The loop itself, in the calling process: from ``t0_ns`` for ``seconds`` of 1 ms periods.
    Returns the lateness summary, the stall count and intervals, and the periods lost."""
    late = Histogram()
    stalls: list[tuple[int, int]] = []
    n_stalls = lost = 0
    k, periods = 0, round(seconds * 1000)
    while k < periods:
        deadline = t0_ns + k * PERIOD_NS
        _sleep_until(deadline, spin_ns)
        now = time.monotonic_ns()
        behind = now - deadline
        late.add(behind)
        if behind > STALL_NS:
            n_stalls += 1
            if len(stalls) < MAX_STALLS:
                stalls.append((deadline, now))
        skip = behind // PERIOD_NS  # deadlines already past: lost, as a node skips them
        lost += skip
        k += 1 + skip
    return {**late.summary("late"), "stalls": n_stalls, "periods_lost": lost,
            "stall_intervals_ns": stalls}


def coincident(a: Sequence[tuple[int, int]], b: Sequence[tuple[int, int]]) -> int:
    """How many intervals of ``a`` overlap at least one of ``b`` (each sorted by start)."""
    count = j = 0
    for start, end in a:
        while j < len(b) and b[j][1] < start:  # b's intervals that end before this one starts
            j += 1
        if j < len(b) and b[j][0] <= end:
            count += 1
    return count


def host_floor(seconds: float, python: str = sys.executable,
               started: Callable[[list[int], int], None] | None = None) -> dict:
    """Run :func:`probe` in one child per role at once (each with the role's real-time means)
    and merge: per role the summary and the means in effect, and the coincident stalls.
    ``started(pids, t0_ns)``, if given, is called once the children run (tests stall them)."""
    t0 = time.monotonic_ns() + START_DELAY_NS
    procs = {role: subprocess.Popen(
        [python, "-m", "hil.bench.hostfloor", "--child", role, "--seconds", str(seconds),
         "--t0-ns", str(t0)], stdout=subprocess.PIPE, text=True, preexec_fn=child_setup)
        for role in ROLES}
    try:
        if started is not None:
            started([p.pid for p in procs.values()], t0)
        raw = {role: json.loads(p.communicate()[0]) for role, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    bad = [r for r, p in procs.items() if p.returncode != 0]
    if bad:
        raise RuntimeError(f"host floor probe {', '.join(bad)} failed")
    out: dict = {"seconds": seconds, "stall_us": STALL_NS // 1000}
    for role in ROLES:
        out[role] = {k: v for k, v in raw[role].items() if k != "stall_intervals_ns"}
    out["coincident_stalls"] = coincident(raw["ecu"]["stall_intervals_ns"],
                                          raw["plant"]["stall_intervals_ns"])
    return out


def _child(role: str, seconds: float, t0_ns: int) -> dict:
    from hil.run.rt import apply

    means = apply(role)
    rt = realtime_policy(means.fifo, means.gc_frozen)
    return {"rt_means": means.as_dict(), **probe(seconds, t0_ns, rt.spin_ns)}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.hostfloor",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--child", choices=ROLES, help=argparse.SUPPRESS)
    ap.add_argument("--t0-ns", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error("--seconds must be > 0")
    if args.child:
        print(json.dumps(_child(args.child, args.seconds, args.t0_ns)))
    else:
        print(json.dumps(host_floor(args.seconds), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
