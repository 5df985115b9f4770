"""``hil run TARGET`` and ``hil run A+B``: a scenario of one target, or of several targets on one
bus."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from itertools import combinations
from pathlib import Path
from typing import Any

from hil.cli.common import Parser, transports_help

GENERIC_KEY_METRICS = (
    "frames_rejected", "final_state", "limp_entered_ms", "deadline_misses",
    "period_jitter_p99_us", "realtime_factor", "bus_load_pct",
)


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    p = sub.add_parser("run", help="run a HIL scenario")
    tsub = p.add_subparsers(dest="target", required=True, metavar="TARGET",
                            parser_class=Parser)
    for name, t in sorted(targets.items()):
        tp = tsub.add_parser(name, help=t.description)
        src = tp.add_mutually_exclusive_group()
        src.add_argument("--profile", default=None,
                         help=f"setpoint profile: {', '.join(t.profiles)} "
                              f"(default {t.default_profile})")
        src.add_argument("--profile-csv", default=None, help=f"CSV file with header {t.csv_header}")
        tp.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
        tp.add_argument("--mode", default="lockstep", help="lockstep (default) or realtime")
        tp.add_argument("--transport", default="auto",
                        help=transports_help())
        tp.add_argument("--channel", default=None,
                        help="bus channel (default: one of the run's own, hil-PID; vcan0 for "
                             "socketcan)")
        tp.add_argument("--share-bus", action="store_true",
                        help="run even if the channel has other members or traffic")
        tp.add_argument("--seed", type=int, default=0, help="plant noise seed")
        for popt in t.profile_options:
            tp.add_argument(f"--{popt.name}", dest=popt.arg, type=float, default=None,
                            help=popt.help)
        for opt in t.options:
            tp.add_argument(f"--{opt.name}", default=None,
                            help=f"{opt.help}: {', '.join(opt.choices)} (default {opt.default})")
        tp.add_argument("--cal", metavar="FILE.toml",
                        help=f"calibration file (`hil params {name} --toml` writes one); "
                             "--set overrides its values")
        if t.plant.params is not None:
            tp.add_argument("--plant", metavar="FILE.toml",
                            help=f"plant parameter file (`hil plant-params {name} --toml` "
                                 "writes one): run another plant")
        tp.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                        help=f"calibration override (see `hil params {name}`)")
        kinds = ", ".join(f"{k}:{v}@T" if v else f"{k}@T" for k, v in t.fault_kinds.items())
        tp.add_argument("--fault", dest="faults", action="append", default=[], metavar="SPEC",
                        help=f"fault injection: {kinds}")
        tp.add_argument("--out", default="out/run", help="output directory (default out/run)")
        tp.add_argument("--rt", default="auto", choices=("auto", "off"),
                        help="realtime mode's real-time means (SCHED_FIFO, a CPU per node, "
                             "mlockall, no garbage collection in the loop): auto (default: "
                             "every one the host permits, a note names the others) or off")
        tp.add_argument("--can-fd", type=float, default=0.0, metavar="MBIT_S",
                        help="run the bus as CAN FD, every frame with bit-rate switch, the data "
                             "phase at MBIT_S Mbit/s (arbitration 1 Mbit/s); 0: classic CAN "
                             "(default)")
        tp.add_argument("--nvm", metavar="DIR", default=None,
                        help="the ECU's non-volatile memory, DIR/<target>/ (default OUT/nvm): "
                             "it boots the newest valid image there, else --cal and --set, "
                             "and `hil flash` writes into it")
        tp.add_argument("--key", dest="key_file", metavar="FILE", default=None,
                        help="project key the ECU checks images and seed/key with (default "
                             "keys/dev.key)")
        tp.add_argument("--allow-downgrade", action="store_true",
                        help="the ECU accepts an image older than its active one")
        tp.add_argument("--flash", metavar="IMAGE@S", default=None,
                        help="lockstep: the bench's flash tool downloads IMAGE into the ECU "
                             "at S simulated seconds, the same frames on every repeat")
        tp.add_argument("--no-plot", action="store_true", help="skip plot.png and timing.png")
        tp.add_argument("--json", action="store_true", help="print all metrics as JSON")
        tp.set_defaults(func=cmd_run)
    _add_system_runs(tsub, targets)


def systems(targets: Mapping[str, Any]) -> list[str]:
    """The runs of several targets on one bus ``hil run`` offers: every combination of two or
    more targets, in the registry's order (``etb+winch``)."""
    names = list(targets)
    return ["+".join(c) for n in range(2, len(names) + 1) for c in combinations(names, n)]


def _add_system_runs(tsub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    for name in systems(targets):
        sp = tsub.add_parser(name, help=f"{' and '.join(name.split('+'))} on one bus (lockstep)")
        sp.add_argument("--profile", dest="profiles", action="append", default=[],
                        metavar="TARGET=NAME", help="a member's profile (default: its default)")
        sp.add_argument("--set", dest="sets", action="append", default=[],
                        metavar="TARGET.NAME=VALUE", help="a member's calibration override")
        sp.add_argument("--fault", dest="faults", action="append", default=[],
                        metavar="TARGET.SPEC", help="a member's fault (as hil run TARGET --fault)")
        sp.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
        sp.add_argument("--mode", default="lockstep", help="lockstep (the only one, for now)")
        sp.add_argument("--transport", default="auto",
                        help=transports_help())
        sp.add_argument("--channel", default=None, help="bus channel (default: the run's own)")
        sp.add_argument("--share-bus", action="store_true",
                        help="run even if the channel has other members or traffic")
        sp.add_argument("--seed", type=int, default=0, help="plant noise seed")
        sp.add_argument("--out", default="out/run",
                        help="output directory: OUT/<target>/ per member, OUT/frames.log and "
                             "OUT/metrics.json for the bus (default out/run)")
        sp.add_argument("--can-fd", type=float, default=5.0, metavar="MBIT_S",
                        help="CAN FD data phase in Mbit/s, every frame with bit-rate switch "
                             "(default 5: two 1 kHz loops take 77 %% of classic CAN at 1 "
                             "Mbit/s, worst case); 0: classic CAN")
        sp.add_argument("--no-plot", action="store_true", help="skip the members' plot.png")
        sp.add_argument("--json", action="store_true", help="print all metrics as JSON")
        sp.set_defaults(func=cmd_run_system)


def _member_items(items: list[str], sep: str, what: str, members: list[str]
                  ) -> dict[str, list[str]]:
    """``["winch.dither_enable=0"]`` -> ``{"winch": ["dither_enable=0"]}`` (RunError: no
    member named)."""
    from hil.errors import RunError

    out: dict[str, list[str]] = {}
    for item in items:
        member, found, rest = item.partition(sep)
        if not found or member not in members:
            raise RunError(f"bad {what} {item!r}: expected one of "
                           f"{', '.join(members)} then {sep!r} ({members[0]}{sep}...)")
        out.setdefault(member, []).append(rest)
    return out


def cmd_run_system(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    from hil.run.config import fd_bitrate, parse_sets
    from hil.run.system import SystemConfig, member_names, run_system

    members = member_names(args.target)
    profiles = {m: v[-1] for m, v in _member_items(args.profiles, "=", "--profile",
                                                   members).items()}
    sets = {m: parse_sets(v) for m, v in _member_items(args.sets, ".", "--set",
                                                       members).items()}
    faults = _member_items(args.faults, ".", "--fault", members)
    sc = SystemConfig(members=members, profiles=profiles, sets=sets, faults=faults,
                      duration_s=args.duration, mode=args.mode, transport=args.transport,
                      channel=args.channel, seed=args.seed, out=args.out,
                      plot=not args.no_plot, share_bus=args.share_bus,
                      fd_data_bitrate=fd_bitrate(args.can_fd))
    m = run_system(sc, announce=True)
    if args.json:
        print(json.dumps(m, indent=2))
        return 0
    for member, mm in m["members"].items():
        print(f"[{member}]")
        for k in targets[member].key_metrics + ("final_state", "frames_rejected"):
            v = mm.get(k)
            print(f"  {k:22s} {v:.3f}" if isinstance(v, float) else f"  {k:22s} {v}")
        ct = m["cross_talk"][member]
        print(f"  {'foreign ids filtered':22s} ECU {ct['ecu_filtered_foreign_ids']}, "
              f"plant {ct['plant_filtered_foreign_ids']}")
    fd = m["can_fd_data_bitrate"]
    bus = f"CAN FD 1/{fd / 1e6:g} Mbit/s" if fd else "classic CAN 1 Mbit/s"
    classic = m["bus_load_dbc_pct_classic"]
    print(f"bus_load_dbc_pct         {m['bus_load_dbc_pct']:.2f} ({bus}, worst case; "
          + (f"classic CAN: {classic:.2f})" if classic is not None else "SecOC: CAN FD only)"))
    print(f"realtime_factor          {m['realtime_factor']:.3f}")
    print(f"results in {args.out}/ (metrics.json, frames.log, bus.dbc, "
          f"{', '.join(f'{x}/' for x in members)})")
    return 0


def cmd_run(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
    target = targets[args.target]
    from hil.run.config import RunConfig, fd_bitrate, parse_sets
    from hil.run.runner import run

    options = {o.name: getattr(args, o.name) for o in target.options
               if getattr(args, o.name) is not None}
    profile_args = {o.arg: getattr(args, o.arg) for o in target.profile_options
                    if getattr(args, o.arg) is not None}
    from hil.calfile import cal_option, plant_option

    cal = cal_option(args.cal, target)
    plant_file = getattr(args, "plant", None)  # only targets whose plant declares parameters
    plant = plant_option(plant_file, target)
    cfg = RunConfig(
        target=target.name, profile=args.profile, profile_csv=args.profile_csv,
        duration_s=args.duration, mode=args.mode, transport=args.transport,
        channel=args.channel, seed=args.seed, options=options, profile_args=profile_args,
        sets=parse_sets(args.sets), cal=cal, cal_file=args.cal, plant=plant, plant_file=plant_file,
        faults=args.faults, out=args.out, plot=not args.no_plot, share_bus=args.share_bus,
        rt=args.rt, fd_data_bitrate=fd_bitrate(args.can_fd), nvm=args.nvm,
        key_file=args.key_file, downgrades=args.allow_downgrade, flash=args.flash,
    )
    m = run(cfg, announce=True)  # a failed or interrupted run raises after writing results
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        for k in target.key_metrics + GENERIC_KEY_METRICS:
            v = m.get(k)
            print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
        for d in m.get("dtcs", []):
            print(f"DTC {d['dtc']} at {d['first_ms']} ms: {d['reason']}")
        files = ["metrics.json", "frames.log", "trace.npz", "bus.dbc"]
        files += [f for f in ("plot.png", "timing.png") if (Path(cfg.out) / f).exists()]
        print(f"results in {cfg.out}/ ({', '.join(files)})")
    return 0
