"""What the commands share: the parser class (one ``error:`` line, exit status 2), the
transport and UDS-bus options, the target arguments taken from the target table."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from typing import Any

Command = Callable[[argparse.Namespace, Mapping[str, Any]], int]


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def transports_help(what: str = "") -> str:
    from canlayer.transport import TRANSPORTS

    return f"{', '.join(TRANSPORTS)} (default auto){what}"


def add_uds_bus(p: argparse.ArgumentParser, targets: list[str]) -> None:
    """The options ``hil flash`` and ``hil diag`` share: the target and the bus of its ECU."""
    from hil.tester.diag import MAX_P2_MS, P2_CLIENT_MS, REQUEST_TIMEOUT_S

    p.add_argument("--target", required=True, metavar="TARGET",
                   help=f"the ECU: {', '.join(targets)}")
    p.add_argument("--transport", default="auto",
                   help=transports_help(": the bus of the running ECU"))
    p.add_argument("--channel", default=None,
                   help="the running ECU's channel (`hil run ... --channel NAME`, or the hil-PID "
                        "it printed; vcan0 for socketcan)")
    p.add_argument("--timeout-s", type=float, default=REQUEST_TIMEOUT_S, metavar="S",
                   help="longest wait for one request's final answer, response-pending "
                        "answers included (hil flash: also for the ECU's reboot; default "
                        f"{REQUEST_TIMEOUT_S:g})")
    p.add_argument("--p2-ms", type=int, default=P2_CLIENT_MS, metavar="MS",
                   help="the tester's P2: how long to wait for the first answer before a "
                        "request counts as lost, for an ECU or gateway slower than the target's "
                        f"own P2 (default {P2_CLIENT_MS}: its P2 + 25 ms for the bus; at most "
                        f"{MAX_P2_MS})")
