"""What the UDS server and SecOC cost the ECU's tick: ``EcuNode.tick()`` timed on the frame
bench (``tests/ecubench.py``), the throttle in RUN, four ways: an ECU without a UDS channel, one
with a silent channel, one a tester fuzzes with a request every few ticks
(``tests/platform/test_uds_fuzz.py``'s generator) in the default session, and one on the secured
bus (SecOC: every received frame verified, every sent one secured; no UDS channel). Prints
median, p99 and max per case (the timing: ``hil.bench.tickcost``, which ``hil bench`` uses for the
winch's tick too).

    python tools/tick_cost.py [--ticks N]

A measurement, not a test: run it on a quiet machine, compare the cases of one run.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "tests" / "platform")]

from ecubench import EcuBench  # noqa: E402
from test_uds_fuzz import VALID, allowed, mutate  # noqa: E402
from udsbench import UdsTester, ecu_with_nvm  # noqa: E402

from firmware.etb import ECU  # noqa: E402
from firmware.node import make_ecu  # noqa: E402
from hil.bench.tickcost import ALL, TickTimer, quantiles  # noqa: E402


def _measure(bench: EcuBench, n: int, tester: UdsTester | None, seed: int) -> list[float]:
    """Microseconds of each ``node.tick()`` (the bench's frame building outside the timing)."""
    rng = random.Random(seed)
    with TickTimer(bench.node, "tick") as timer:
        bench.to_run()
        timer.clear()
        while timer.count < n:
            if tester is not None and rng.random() < 0.3:
                req = mutate(rng, rng.choice(VALID))
                if allowed(req, anything=False):
                    tester.send(req, check=False)
            bench.step(30.0)
            if tester is not None:
                tester.ticks += 1
    return timer.us[ALL]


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
        q = quantiles(_measure(bench, args.ticks, tester, 1))
        print(f"{name:28s} tick median {q['median']:6.1f} us, p99 {q['p99']:6.1f} us, "
              f"max {q['max']:7.1f} us ({q['n']} ticks"
              + (f", {node.diag.requests} requests)" if fuzz else ")"))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
