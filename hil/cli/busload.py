"""``hil busload``: the bus load a target's DBC files (or several targets' on one bus) give."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from hil.cli.run import systems
from hil.run.config import fd_bitrate
from hil.targets import DEFAULT_TARGET


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    bl = sub.add_parser("busload", help="bus load of a target's DBCs at 1 Mbit/s")
    bl.add_argument("target", nargs="?", default=DEFAULT_TARGET,
                    choices=sorted(targets) + systems(targets))
    bl.add_argument("--can-fd", type=float, default=0.0, metavar="MBIT_S",
                    help="CAN FD with bit-rate switch, data phase MBIT_S Mbit/s (0: classic)")
    bl.add_argument("--secoc", action="store_true",
                    help="the bus with authenticated frames (SecOC: 16-byte CAN FD frames; "
                         "needs --can-fd)")
    bl.set_defaults(func=cmd_busload)


def cmd_busload(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from canlayer.busload import bus_load_from_dbc

    names = args.target.split("+")
    spec = targets[names[0]].bus_spec([targets[n] for n in names[1:]])
    fd = fd_bitrate(args.can_fd)
    bus = f"CAN FD 1/{fd / 1e6:g} Mbit/s" if fd else "1 Mbit/s"
    if args.secoc:
        from canlayer.image import DEV_KEY_PATH, load_key
        from hil.errors import RunError

        if not fd:
            raise RunError("--secoc needs --can-fd MBIT_S: the secured frames are 16 bytes")
        spec = spec.secured(load_key(DEV_KEY_PATH), 0)  # the key changes no length
        bus += " with SecOC"
    for lockstep in (True, False):
        r = bus_load_from_dbc(spec, lockstep=lockstep, fd_data_bitrate=fd)
        print(f"{'lockstep' if lockstep else 'realtime'}: {r['total_pct']:.2f} % "
              f"worst case at {bus}")
    return 0
