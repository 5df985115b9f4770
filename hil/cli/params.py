"""``hil params`` and ``hil plant-params``: a target's calibration or plant parameters."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from typing import Any

from hil.targets import DEFAULT_TARGET


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    for cmd, what, toml_help in (
            ("params", "calibration", "the full default calibration as a TOML file (for --cal)"),
            ("plant-params", "plant", "the full default plant as a TOML file (for hil run "
                                      "--plant)")):
        pp = sub.add_parser(cmd, help=f"list a target's {what} parameters, by group")
        pp.add_argument("target", nargs="?", default=DEFAULT_TARGET, choices=sorted(targets))
        pp.add_argument("--toml", action="store_true", help=f"print {toml_help}")
        pp.add_argument("--json", action="store_true",
                        help="print them as a JSON list (name, kind, default, unit, lo, hi, "
                             "choices, group, doc)")
        pp.set_defaults(func=cmd_params, what=what)


def cmd_params(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    import shutil

    from hil.errors import RunError

    what = args.what
    t = targets[args.target]
    params = t.ecu.params if what == "calibration" else t.plant.params
    if params is None:
        raise RunError(f"target {args.target} declares no plant parameters")
    if args.toml:
        from hil.calfile import to_toml

        sys.stdout.write(to_toml(params, args.target, what=what))
    elif args.json:
        print(json.dumps(params.to_dict(), indent=2))
    else:
        width = max(100, shutil.get_terminal_size((120, 24)).columns)
        sys.stdout.write(params.format_table(width=width))
    sys.stdout.flush()  # a closed pipe (`hil params | head`) is seen here, not at exit
    return 0
