"""``hil replay LOG --target T``: log-replay regression of a lone ECU."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    p = sub.add_parser("replay", help="replay a recorded log's input frames into a lone ECU "
                                      "and compare its frames with the recording's")
    p.add_argument("log", metavar="LOG", help="candump -L log (a run's frames.log, candump -L "
                                              "of a vehicle bus)")
    p.add_argument("--target", required=True,
                   help=f"the ECU's target ({', '.join(sorted(targets))})")
    p.add_argument("--dbc", action="append", default=[], metavar="FILE",
                   help="DBC file the log is read with (repeatable; default: the log's "
                        "neighbouring bus.dbc, else the target's)")
    p.add_argument("--out", default="out/replay", metavar="DIR",
                   help="output directory: replay.json, replayed.log (default out/replay)")
    p.add_argument("--signal-tol", action="append", default=[], metavar="NAME=TOL",
                   help="compare decoded signals, NAME (SIGNAL or MESSAGE.SIGNAL) within TOL "
                        "in its DBC unit (others exactly; E2E and SecOC fields left out)")
    p.add_argument("--cal", metavar="FILE.toml", help="calibration file, as hil run --cal")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override, as hil run --set")
    p.add_argument("--key", dest="key_file", metavar="FILE", default=None,
                   help="project key (SecOC, the ECU's NVM; default keys/dev.key)")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.logs.replay import cmd_replay as replay

    return replay(args)
