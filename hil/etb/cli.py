"""The throttle's own command: ``hil bound``, the time-optimal step of its plant."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from typing import Any


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    bd = sub.add_parser("bound", help="time-optimal 10-90 %% rise time of a throttle step")
    bd.add_argument("--from-pct", type=float, default=10.0)
    bd.add_argument("--to-pct", type=float, default=80.0)
    bd.add_argument("--duty-max", type=float, default=0.9)
    bd.set_defaults(func=cmd_bound)


def cmd_bound(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.errors import RunError
    from plant_emulator.etb.time_optimal import time_optimal_step

    for flag, pct in (("--from-pct", args.from_pct), ("--to-pct", args.to_pct)):
        if not 0.0 <= pct <= 100.0:
            raise RunError(f"bad {flag} {pct!r}: percent of travel 0..100 expected")
    if args.from_pct == args.to_pct:
        raise RunError("--from-pct and --to-pct are equal: no step")
    if not 0.0 < args.duty_max <= 1.0:
        raise RunError(f"bad --duty-max {args.duty_max!r}: a duty cycle in (0, 1] expected")
    try:
        r = time_optimal_step(from_pct=args.from_pct, to_pct=args.to_pct,
                              duty_limit=args.duty_max)
    except ValueError as exc:
        raise RunError(f"no time-optimal step: {exc}") from None
    r.pop("run", None)
    print(json.dumps(r, indent=2))
    return 0
