"""``hil log split`` and ``hil log plot``: tools for candump ``-L`` logs."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from hil.cli.common import Parser


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    from hil.logs.tools import MAX_SIGNALS

    """``hil log split`` and ``hil log plot``."""
    p = sub.add_parser("log", help="candump -L logs (frames.log): split by sender, plot signals")
    lsub = p.add_subparsers(dest="log_cmd", required=True, metavar="COMMAND",
                            parser_class=Parser)
    dbc_help = ("DBC file (repeatable; default: the log's neighbouring bus.dbc, else the "
                "project's dbc/*.dbc)")
    s = lsub.add_parser("split", help="the frames one node sends (its DBC messages), as a "
                                      "candump -L log canplayer and can.player replay")
    s.add_argument("log", metavar="LOG", help="candump -L log (a run's frames.log)")
    s.add_argument("--node", required=True, metavar="NAME",
                   help="the DBC node (BO_ transmitter) whose frames to keep, e.g. ETB_ECU")
    s.add_argument("--dbc", action="append", default=[], metavar="FILE", help=dbc_help)
    s.add_argument("--out", metavar="FILE", help="the log to write (default: stdout)")
    pl = lsub.add_parser("plot", help="signals decoded from a log, one axis each, vs time")
    pl.add_argument("log", metavar="LOG", help="candump -L log (a run's frames.log)")
    pl.add_argument("--signals", required=True, metavar="A,B[,C]",
                    help=f"up to {MAX_SIGNALS} signals, SIGNAL or MESSAGE.SIGNAL")
    pl.add_argument("--dbc", action="append", default=[], metavar="FILE", help=dbc_help)
    pl.add_argument("--out", metavar="FILE.png",
                    help="the PNG to write (default: LOG's folder, <log name>-signals.png)")
    s.set_defaults(func=cmd_split)
    pl.set_defaults(func=cmd_plot)


def cmd_split(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.logs.tools import cmd_split as split

    return split(args)


def cmd_plot(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.logs.tools import cmd_plot as plot

    return plot(args)
