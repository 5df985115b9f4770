"""``hil diag``: the workshop tool (DIDs, live values, DTCs over UDS)."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from hil.cli.common import Parser, add_uds_bus


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    from hil.tester.diag import FIXED_BY_NAME, LIVE_WORD

    p = sub.add_parser("diag", help="workshop tool: read DIDs and live values, read and clear "
                                    "DTCs over UDS")
    add_uds_bus(p, sorted(targets))
    dsub = p.add_subparsers(dest="diag_cmd", required=True, metavar="COMMAND",
                            parser_class=Parser)
    dsub.add_parser("read-dtc", help="DTCs with status, first occurrence and freeze value")
    dsub.add_parser("clear-dtc", help="clear every DTC (14 FFFFFF)")
    r = dsub.add_parser("read", help="read data identifiers (22)")
    r.add_argument("dids", nargs="+", metavar="DID",
                   help=f"a number (0xF189), {', '.join(FIXED_BY_NAME)}, {LIVE_WORD} (every "
                        "live signal) or a live signal (ETB_STATUS.PositionPct)")
    p.set_defaults(func=cmd_diag)



def cmd_diag(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.tester.diag import cmd_diag as diag

    return diag(args)
