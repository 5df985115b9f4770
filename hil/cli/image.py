"""``hil image build`` and ``hil image show``: calibration images."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from hil.cli.common import Parser


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    from canlayer.image import IMAGE_KINDS

    p = sub.add_parser("image", help="calibration images: build one from a calibration file, "
                                     "show what one holds")
    isub = p.add_subparsers(dest="image_cmd", required=True, metavar="COMMAND",
                            parser_class=Parser)
    b = isub.add_parser("build", help="build an image from a calibration file")
    b.add_argument("--target", required=True, help=f"the ECU: {', '.join(sorted(targets))}")
    b.add_argument("--cal", required=True, metavar="FILE.toml",
                   help="calibration file (firmware/<target>/default_calibration.toml, or "
                        "`hil params TARGET --toml`); keys it leaves out keep their defaults")
    b.add_argument("--version", required=True, metavar="X.Y.Z",
                   help="software version in the header, each part 0..65535")
    b.add_argument("--out", required=True, metavar="FILE", help="image file to write")
    b.add_argument("--key", metavar="FILE",
                   help="key file for the HMAC-SHA256 tag (default keys/dev.key)")
    b.add_argument("--kind", default="calibration", choices=tuple(IMAGE_KINDS),
                   help="image kind in the header (default calibration)")
    s = isub.add_parser("show", help="decoded header and parameters, CRC and tag status "
                                     "(exit 1 if a check fails)")
    s.add_argument("file", metavar="FILE", help="image file")
    s.add_argument("--key", metavar="FILE",
                   help="key file the tag is checked with (default keys/dev.key)")
    s.add_argument("--json", action="store_true", help="print it as JSON")
    b.set_defaults(func=cmd_build)
    s.set_defaults(func=cmd_show)



def cmd_build(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.tester.image import cmd_build as build

    return build(args)


def cmd_show(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.tester.image import cmd_show as show

    return show(args)
