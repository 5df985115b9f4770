"""``hil``: the bench's command line (``hil run``, ``hil bench``, ``hil bound``, ``hil busload``).

User errors print one ``error: ...`` line and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys

from hil.faults import FAULT_KINDS
from hil.profiles import PROFILES
from hil.transport import TRANSPORTS

KEY_METRICS = (
    "rms_error_pct", "max_abs_error_pct", "rise_time_ms", "rise_time_bound_ms", "overshoot_pct",
    "settling_time_ms", "steady_state_error_pct", "max_stick_ms", "frames_rejected",
    "final_state", "limp_entered_ms", "deadline_misses", "period_jitter_p99_us",
    "realtime_factor", "bus_load_pct",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a HIL scenario")
    p.add_argument("target", choices=["etb"], help="ECU target")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--profile", default=None, help=f"setpoint profile: {', '.join(PROFILES)}")
    src.add_argument("--profile-csv", default=None, help="CSV file with header t_s,setpoint_pct")
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
    p.add_argument("--mode", default="lockstep", help="lockstep (default) or realtime")
    p.add_argument("--transport", default="auto", help=f"{', '.join(TRANSPORTS)} (default auto)")
    p.add_argument("--channel", default=None, help="bus channel (default hil0 / vcan0)")
    p.add_argument("--seed", type=int, default=0, help="plant noise seed")
    p.add_argument("--compensation", default="stribeck", help="off, coulomb or stribeck")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override (see README / `hil params`)")
    kinds = ", ".join(f"{k}:{v}@T" if v else f"{k}@T" for k, v in FAULT_KINDS.items())
    p.add_argument("--fault", dest="faults", action="append", default=[], metavar="SPEC",
                   help=f"fault injection: {kinds}")
    p.add_argument("--out", default="out/run", help="output directory (default out/run)")
    p.add_argument("--no-plot", action="store_true", help="skip plot.png")
    p.add_argument("--json", action="store_true", help="print all metrics as JSON")


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog="hil", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    _add_run(sub)
    b = sub.add_parser("bench", help="benchmark: lockstep speed, tick cost, realtime jitter")
    b.add_argument("--duration", type=float, default=10.0, help="lockstep run length (s)")
    b.add_argument("--realtime-duration", type=float, default=60.0, help="realtime run (s)")
    b.add_argument("--out", default="out/bench")
    bd = sub.add_parser("bound", help="time-optimal 10-90 %% rise time of a step")
    bd.add_argument("--from-pct", type=float, default=10.0)
    bd.add_argument("--to-pct", type=float, default=80.0)
    bd.add_argument("--duty-max", type=float, default=0.9)
    sub.add_parser("busload", help="bus load of dbc/etb.dbc at 1 Mbit/s")
    sub.add_parser("params", help="list the ETB calibration parameters")
    args = parser.parse_args(argv)
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `hil params | head`
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - user-facing: one line, no traceback
        from hil.runner import RunError

        if isinstance(exc, RunError):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise


def _dispatch(args: argparse.Namespace) -> int:
    if args.cmd == "run":
        return _cmd_run(args)
    if args.cmd == "bench":
        from hil.bench import run_bench

        print(json.dumps(run_bench(args.duration, args.realtime_duration, args.out), indent=2))
        return 0
    if args.cmd == "bound":
        from plant_emulator.bound import time_optimal_step

        r = time_optimal_step(from_pct=args.from_pct, to_pct=args.to_pct,
                              duty_limit=args.duty_max)
        r.pop("run", None)
        print(json.dumps(r, indent=2))
        return 0
    if args.cmd == "busload":
        from hil.busload import bus_load_from_dbc
        from hil.frames import load_dbc

        db = load_dbc()
        for lockstep in (True, False):
            r = bus_load_from_dbc(db, lockstep=lockstep)
            print(f"{'lockstep' if lockstep else 'realtime'}: {r['total_pct']:.2f} % "
                  "worst case at 1 Mbit/s")
        return 0
    if args.cmd == "params":
        from firmware.etb.calibration import PARAMS

        for p in PARAMS:
            print(f"{p.name:24s} {p.default:<10g} [{p.lo:g}, {p.hi:g}] {p.unit:8s} {p.doc}")
        return 0
    return 2


def _cmd_run(args: argparse.Namespace) -> int:
    from hil.runner import RunConfig, RunError, parse_sets, run

    cfg = RunConfig(
        profile=args.profile if args.profile or args.profile_csv else "step",
        profile_csv=args.profile_csv, duration_s=args.duration, mode=args.mode,
        transport=args.transport, channel=args.channel, seed=args.seed,
        compensation=args.compensation, sets=parse_sets(args.sets), faults=args.faults,
        out=args.out, plot=not args.no_plot,
    )
    m = run(cfg)
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        for k in KEY_METRICS:
            v = m.get(k)
            print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
        for d in m.get("dtcs", []):
            print(f"DTC {d['dtc']} at {d['first_ms']} ms: {d['reason']}")
        print(f"results in {cfg.out}/ (metrics.json, frames.log, plot.png, trace.npz)")
    if m.get("interrupted"):
        raise RunError(f"interrupted; partial results in {cfg.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
