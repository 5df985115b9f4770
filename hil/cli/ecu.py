"""``hil ecu``: one ECU alone on a bus, in real time, for a flash or diagnostic tool."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    from canlayer.transport import TRANSPORTS

    p = sub.add_parser("ecu", help="one ECU alone on a bus, in real time, for a flash or "
                                   "diagnostic tool (no plant: INIT, actuator off)")
    p.add_argument("--target", required=True, choices=sorted(targets))
    p.add_argument("--transport", default="unix", help=f"{', '.join(TRANSPORTS)} (default unix)")
    p.add_argument("--channel", required=True, help="the bus channel the tools join")
    p.add_argument("--nvm", default="nvm", metavar="DIR",
                   help="the ECU's non-volatile memory, DIR/<target>/, kept between starts "
                        "(default ./nvm)")
    p.add_argument("--key", dest="key_file", metavar="FILE", default=None,
                   help="project key (default keys/dev.key)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override used when no valid image boots")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--allow-downgrade", action="store_true",
                   help="accept an image older than the active one")
    p.set_defaults(func=cmd_ecu)


def cmd_ecu(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.errors import RunError
    from hil.run.config import MAX_DURATION_S, RunConfig, parse_sets
    from hil.run.ecu import run_ecu

    if args.duration is not None and not 0 < args.duration <= MAX_DURATION_S:
        raise RunError(f"bad --duration {args.duration!r}: seconds > 0 and at most "
                       f"{MAX_DURATION_S} expected")
    key = RunConfig(target=args.target, key_file=args.key_file).key()
    return run_ecu(args.target, args.transport, args.channel, args.nvm, key,
                   parse_sets(args.sets), args.duration, args.allow_downgrade)
