"""The winch's own commands: ``hil characterize winch`` (the paper's valve and efficiency
experiments) and ``hil plot-compare`` (two runs of one reference side by side)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    from hil.cli.common import Parser, transports_help
    from hil.winch.characterize import CHOICES

    p = sub.add_parser("characterize", help="the winch paper's valve and efficiency "
                                            "experiments on the emulated plant")
    tsub = p.add_subparsers(dest="target", required=True, metavar="TARGET",
                            parser_class=Parser)
    w = tsub.add_parser("winch", help="proportional-valve winch")
    w.add_argument("experiment", choices=CHOICES,
                   help="hysteresis (dither off/on), deadband, gain (Fig. 2, and the check "
                        "of the correction), efficiency (Fig. 8), all (the four; the "
                        "measured dead band and gain in OUT/calibration.toml)")
    w.add_argument("--out", default="out/characterize",
                   help="output directory: characterize.json, calibration.toml, one PNG per "
                        "experiment, runs/ (default out/characterize)")
    w.add_argument("--transport", default="auto", help=transports_help())
    w.add_argument("--seed", type=int, default=0, help="plant noise seed")
    w.add_argument("--cal", metavar="FILE.toml", help="calibration to start from")
    w.add_argument("--plant", metavar="FILE.toml",
                   help="plant parameter file (`hil plant-params winch --toml` writes one)")
    w.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override in every experiment's run")
    w.set_defaults(func=cmd_characterize)

    p = sub.add_parser("plot-compare", help="two winch runs of one reference side by side "
                                            "(the paper's Figs. 6 and 7, PID | MPC): "
                                            "reference and response, error, their std")
    p.add_argument("run_a", metavar="RUN_PID", help="a winch run folder (hil run winch --out "
                                                    "DIR): the left column")
    p.add_argument("run_b", metavar="RUN_MPC", help="another run of the same reference (--set "
                                                    "winch_controller=mpc): the right column")
    p.add_argument("--out", default="out/pid_vs_mpc.png", metavar="FILE.png",
                   help="the PNG to write (default out/pid_vs_mpc.png)")
    p.set_defaults(func=cmd_plot_compare)


def cmd_characterize(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    target = targets[args.target]
    from hil.calfile import cal_option, plant_option
    from hil.errors import RunError
    from hil.run.config import parse_sets
    from hil.run.experiment import IdentifyConfig
    from hil.winch.characterize import run_characterize

    cal = cal_option(args.cal, target)
    plant = plant_option(args.plant, target)
    run_fields = {"plant": plant, "plant_file": args.plant} if args.plant is not None else {}
    try:
        sets = parse_sets(args.sets)
        target.ecu.params.resolve({**cal, **sets})
    except ValueError as exc:  # CalibrationError
        raise RunError(str(exc)) from None
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot use output directory {out}: {exc.strerror or exc}") from None
    icfg = IdentifyConfig(target=target.name, out=str(out), transport=args.transport,
                          seed=args.seed, cal=cal, cal_file=args.cal, sets=sets,
                          run_fields=run_fields)
    r = run_characterize(args.experiment, icfg,
                         lambda line: print(line, file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2))
    print(f"results in {out}/ (characterize.json, *.png, runs/"
          f"{', calibration.toml' if r['measured_calibration'] else ''})", file=sys.stderr)
    return 0


def cmd_plot_compare(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.winch.plot import plot_compare

    fig = plot_compare(Path(args.run_a), Path(args.run_b), Path(args.out))
    titles = "; ".join(ax.get_title("left") for ax in fig.axes if ax.get_title("left"))
    print(f"wrote {args.out} ({titles})")
    return 0
