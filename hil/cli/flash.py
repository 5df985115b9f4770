"""``hil flash``: a calibration image into a running ECU over UDS."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from hil.cli.common import add_uds_bus


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    p = sub.add_parser("flash", help="download a calibration image into a running ECU over "
                                     "UDS, then check that it booted it")
    add_uds_bus(p, sorted(targets))
    p.add_argument("--image", required=True, metavar="FILE", help="image (`hil image build`)")
    p.add_argument("--key", metavar="FILE",
                   help="key file the seed/key secret comes from (default keys/dev.key)")
    p.set_defaults(func=cmd_flash)



def cmd_flash(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.tester.flash import cmd_flash as flash

    return flash(args)
