"""``hil bench``: the bench measured (lockstep speed, tick cost, realtime jitter); its parts
come from the platform and the targets (``hil.bench.benchmark``)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from typing import Any


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    from hil.bench.benchmark import options, parts

    every = parts(targets)
    b = sub.add_parser("bench", help="benchmark: lockstep speed, tick cost, realtime jitter")
    b.add_argument("--duration", type=float, default=10.0, help="lockstep run length (s)")
    b.add_argument("--realtime-duration", type=float, default=60.0, help="realtime run (s)")
    b.add_argument("--out", default="out/bench")
    b.add_argument("--rt", default="both", choices=("both", "auto", "off"),
                   help="realtime run with the real-time means (auto), without (off), or "
                        "one of each (both, default)")
    needs = "; ".join(f"{p.name} runs after {', '.join(p.needs)}" for p in every.values()
                      if p.needs)
    b.add_argument("--only", default="all", choices=("all", *every),
                   help="one part of the bench alone (all: every part, default)"
                        + (f"; {needs}" if needs else ""))
    for o in options(targets):
        b.add_argument(o.flag, dest=o.dest, type=float, default=o.default, help=o.help)
    b.set_defaults(func=cmd_bench)


def cmd_bench(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.bench.benchmark import BenchContext, options, run_bench
    from hil.errors import RunError
    from hil.run.config import MAX_DURATION_S

    own = {o.dest: (o.flag, getattr(args, o.dest)) for o in options(targets)}
    for flag, value in (("--duration", args.duration),
                        ("--realtime-duration", args.realtime_duration), *own.values()):
        if not 0 < value <= MAX_DURATION_S:
            raise RunError(f"bad {flag} {value!r}: seconds > 0 and at most "
                           f"{MAX_DURATION_S} expected")
    ctx = BenchContext(duration_s=args.duration, realtime_duration_s=args.realtime_duration,
                       out=args.out, rt=args.rt,
                       options={dest: value for dest, (_flag, value) in own.items()})
    print(json.dumps(run_bench(ctx, args.only, targets), indent=2))
    return 0
