"""``hil identify EXPERIMENT``: a target's identification experiments through the HIL (the
experiments come from the target table: ``Target.identify``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil.cli.common import transports_help


def experiments(targets: Mapping[str, Any]) -> dict[str, Any]:
    """Experiment name -> the target that offers it (each name belongs to one target)."""
    return {name: t for t in targets.values() if t.identify is not None
            for name in t.identify.choices}


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    offered = experiments(targets)
    helps = "; ".join(f"{t.name}: {t.identify.help}" for t in targets.values()
                      if t.identify is not None)
    p = sub.add_parser("identify", help="identify a target's plant: experiments through the "
                                        "HIL, fits, a calibration file")
    p.add_argument("experiment", choices=tuple(offered), help=helps)
    p.add_argument("--out", default="out/identify",
                   help="output directory: identified.json, calibration.toml, runs/, and the "
                        "target's figure (default out/identify)")
    p.add_argument("--transport", default="auto", help=transports_help())
    p.add_argument("--mode", default="lockstep", help="lockstep (default) or realtime")
    p.add_argument("--seed", type=int, default=0, help="plant noise seed")
    p.add_argument("--cal", metavar="FILE.toml",
                   help="calibration to start from (sensor lines, current loop, and the "
                        "nominal model the temporary servo uses); the identified values "
                        "replace its keys in OUT/calibration.toml")
    p.add_argument("--plant", metavar="FILE.toml",
                   help="plant parameter file (`hil plant-params TARGET --toml` writes one): "
                        "identify another plant; identified.json compares with it")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override applied to every experiment's run, over the "
                        "experiment's own temporary calibration")
    p.add_argument("--fault", dest="faults", action="append", default=[], metavar="SPEC",
                   help="fault injection in every experiment's run (as hil run TARGET --fault)")
    p.set_defaults(func=cmd_identify)


def cmd_identify(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    import importlib

    from hil.calfile import cal_option, plant_option
    from hil.errors import RunError
    from hil.run.config import parse_sets
    from hil.run.experiment import IdentifyConfig

    target = experiments(targets)[args.experiment]
    cal = cal_option(args.cal, target)
    plant = plant_option(args.plant, target)
    run_fields = {"plant": plant, "plant_file": args.plant} if args.plant is not None else {}
    sets = parse_sets(args.sets)
    try:
        target.ecu.params.resolve({**cal, **sets})
    except ValueError as exc:
        raise RunError(f"--set {exc}" if sets else f"--cal {args.cal}: {exc}") from None
    out = Path(args.out)
    if not args.out.strip():
        raise RunError("bad --out '': an output directory expected")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot use output directory {out}: {exc.strerror or exc}") from None
    icfg = IdentifyConfig(target=target.name, out=str(out), transport=args.transport,
                          mode=args.mode, seed=args.seed, cal=cal, cal_file=args.cal,
                          sets=sets, faults=list(args.faults), run_fields=run_fields)

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    run_identify = importlib.import_module(target.identify.module).run_identify
    r = run_identify(args.experiment, icfg, progress)
    width = max(len(k) for k in r["identified"])
    print(f"{'value':{width}s} {'identified':>12s} {'true':>12s} {'error %':>8s}")
    for key, e in r["identified"].items():
        err = "-" if e["error_pct"] is None else f"{e['error_pct']:+.1f}"
        true = "-" if e["true"] is None else f"{e['true']:.5g}"
        note = ("  (not resolvable: <= {:.3g})".format(e["upper_bound"])
                if e.get("resolvable") is False else "")
        print(f"{key:{width}s} {e['value']:12.5g} {true:>12s} {err:>8s}{note}")
    files = ", ".join(("identified.json", "calibration.toml", *target.identify.figures,
                       "runs/"))
    print(f"results in {out}/ ({files}); hil run {target.name} --cal {out}/calibration.toml "
          "runs with it")
    return 0
