"""What the UDS server and SecOC cost the ECU's tick: ``EcuNode.tick()`` timed on the frame
bench (``tests/ecubench.py``), the throttle in RUN, four ways: an ECU without a UDS channel, one
with a silent channel, one a tester fuzzes with a request every few ticks
(``tests/platform/test_uds_fuzz.py``'s generator) in the default session, and one on the secured
bus (SecOC: every received frame verified, every sent one secured; no UDS channel). Prints
median, p99 and max per case.

    python tools/tick_cost.py [--ticks N]

A measurement, not a test: run it on a quiet machine, compare the cases of one run.
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "tests" / "platform")]

from ecubench import EcuBench  # noqa: E402
from test_uds_fuzz import VALID, allowed, mutate  # noqa: E402
from udsbench import UdsTester, ecu_with_nvm  # noqa: E402

from firmware.etb import ECU  # noqa: E402
from firmware.node import make_ecu  # noqa: E402


def _measure(bench: EcuBench, n: int, tester: UdsTester | None, seed: int) -> list[float]:
    """Microseconds of each ``node.tick()`` (the bench's frame building outside the timing)."""
    rng = random.Random(seed)
    node = bench.node
    real_tick = node.tick
    out: list[float] = []

    def timed() -> list:  # type: ignore[type-arg]
        t0 = time.perf_counter_ns()
        frames = real_tick()
        out.append((time.perf_counter_ns() - t0) / 1000)
        return frames

    node.tick = timed  # type: ignore[method-assign]
    try:
        bench.to_run()
        out.clear()
        while len(out) < n:
            if tester is not None and rng.random() < 0.3:
                req = mutate(rng, rng.choice(VALID))
                if allowed(req, anything=False):
                    tester.send(req, check=False)
            bench.step(30.0)
            if tester is not None:
                tester.ticks += 1
    finally:
        node.tick = real_tick  # type: ignore[method-assign]
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=20_000)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="tick-cost-"))
    spec = EcuBench().spec
    secured = EcuBench(secoc=True).spec
    cases = {
        "no UDS channel (key None)": (make_ecu(ECU, spec), False, False),
        "UDS channel, silent": (ecu_with_nvm(tmp / "silent"), False, False),
        "UDS channel, fuzzed": (ecu_with_nvm(tmp / "fuzzed"), True, False),
        "SecOC, no UDS channel": (make_ecu(ECU, secured, {"secoc": 1}), False, True),
    }
    for name, (node, fuzz, secoc) in cases.items():
        bench = EcuBench(node=node, secoc=secoc)
        tester = UdsTester(node, step=lambda b=bench: b.step(30.0)) if fuzz else None
        us = sorted(_measure(bench, args.ticks, tester, 1))
        p99 = us[int(0.99 * (len(us) - 1))]
        print(f"{name:28s} tick median {statistics.median(us):6.1f} us, p99 {p99:6.1f} us, "
              f"max {us[-1]:7.1f} us ({len(us)} ticks"
              + (f", {node.diag.requests} requests)" if fuzz else ")"))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
