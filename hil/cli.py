"""``hil``: the bench's command line (``hil run``, ``hil identify``, ``hil characterize``,
``hil bench``, ``hil bound``, ``hil busload``, ``hil params``, ``hil plant-params``,
``hil image``, ``hil flash``, ``hil diag``, ``hil plot-compare``, ``hil log``,
``hil campaign``, ``hil replay``).

User errors print one ``error: ...`` line and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

GENERIC_KEY_METRICS = (
    "frames_rejected", "final_state", "limp_entered_ms", "deadline_misses",
    "period_jitter_p99_us", "realtime_factor", "bus_load_pct",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def _add_run(sub: argparse._SubParsersAction, targets: dict) -> None:
    from canlayer.transport import TRANSPORTS

    p = sub.add_parser("run", help="run a HIL scenario")
    tsub = p.add_subparsers(dest="target", required=True, metavar="TARGET",
                            parser_class=_Parser)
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
                        help=f"{', '.join(TRANSPORTS)} (default auto)")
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
    _add_system_runs(tsub, targets)


def systems(targets: dict) -> list[str]:
    """The runs of several targets on one bus ``hil run`` offers: every combination of two or
    more targets, in the registry's order (``etb+winch``)."""
    from itertools import combinations

    names = list(targets)
    return ["+".join(c) for n in range(2, len(names) + 1) for c in combinations(names, n)]


def _add_system_runs(tsub: argparse._SubParsersAction, targets: dict) -> None:
    from canlayer.transport import TRANSPORTS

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
                        help=f"{', '.join(TRANSPORTS)} (default auto)")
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


def fd_bitrate(mbit_s: float) -> int | None:
    """``--can-fd MBIT_S``: the data phase's bit rate (None: 0, classic CAN)."""
    import math

    from hil.config import RunError

    if not math.isfinite(mbit_s) or mbit_s < 0:
        raise RunError(f"bad --can-fd {mbit_s!r}: Mbit/s of the data phase expected (0: classic)")
    return None if mbit_s == 0 else round(mbit_s * 1e6)


def _member_items(items: list[str], sep: str, what: str, members: list[str]
                  ) -> dict[str, list[str]]:
    """``["winch.dither_enable=0"]`` -> ``{"winch": ["dither_enable=0"]}`` (RunError: no
    member named)."""
    from hil.config import RunError

    out: dict[str, list[str]] = {}
    for item in items:
        member, found, rest = item.partition(sep)
        if not found or member not in members:
            raise RunError(f"bad {what} {item!r}: expected one of "
                           f"{', '.join(members)} then {sep!r} ({members[0]}{sep}...)")
        out.setdefault(member, []).append(rest)
    return out


def _cmd_run_system(args: argparse.Namespace) -> int:
    from hil.config import parse_sets
    from hil.system import SystemConfig, member_names, run_system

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
    from hil.targets import get_target

    for member, mm in m["members"].items():
        print(f"[{member}]")
        for k in get_target(member).key_metrics + ("final_state", "frames_rejected"):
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


def _add_identify(sub: argparse._SubParsersAction) -> None:
    from canlayer.transport import TRANSPORTS
    from hil.etb.identify import CHOICES
    from hil.winch.identify import CHOICES as WINCH_CHOICES

    p = sub.add_parser("identify", help="identify the throttle body or the winch's prediction "
                                        "model: experiments through the HIL, fits, a "
                                        "calibration file")
    p.add_argument("experiment", choices=CHOICES + WINCH_CHOICES,
                   help="the throttle: spring (quasi-static ramp), stribeck (friction against "
                        "speed), frf (closed-loop multisine, G_th), all (the three, one "
                        "calibration); winch: the MPC's prediction model (gain and time "
                        "constant from corrected voltage to speed)")
    p.add_argument("--out", default="out/identify",
                   help="output directory: identified.json, calibration.toml, identify.png, "
                        "runs/ (default out/identify)")
    p.add_argument("--transport", default="auto", help=f"{', '.join(TRANSPORTS)} (default auto)")
    p.add_argument("--mode", default="lockstep", help="lockstep (default) or realtime")
    p.add_argument("--seed", type=int, default=0, help="plant noise seed")
    p.add_argument("--cal", metavar="FILE.toml",
                   help="calibration to start from (sensor lines, current loop, and the "
                        "nominal model the temporary servo uses); the identified values "
                        "replace its keys in OUT/calibration.toml")
    p.add_argument("--plant", metavar="FILE.toml",
                   help="plant parameter file (`hil plant-params etb --toml` writes one): "
                        "identify another throttle body; identified.json compares with it")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override applied to every experiment's run, over the "
                        "experiment's own temporary calibration")
    p.add_argument("--fault", dest="faults", action="append", default=[], metavar="SPEC",
                   help="fault injection in every experiment's run (as hil run etb --fault)")


def _add_characterize(sub: argparse._SubParsersAction) -> None:
    from canlayer.transport import TRANSPORTS
    from hil.winch.characterize import CHOICES

    p = sub.add_parser("characterize", help="the winch paper's valve and efficiency "
                                            "experiments on the emulated plant")
    tsub = p.add_subparsers(dest="target", required=True, metavar="TARGET",
                            parser_class=_Parser)
    w = tsub.add_parser("winch", help="proportional-valve winch")
    w.add_argument("experiment", choices=CHOICES,
                   help="hysteresis (dither off/on), deadband, gain (Fig. 2, and the check "
                        "of the correction), efficiency (Fig. 8), all (the four; the "
                        "measured dead band and gain in OUT/calibration.toml)")
    w.add_argument("--out", default="out/characterize",
                   help="output directory: characterize.json, calibration.toml, one PNG per "
                        "experiment, runs/ (default out/characterize)")
    w.add_argument("--transport", default="auto", help=f"{', '.join(TRANSPORTS)} (default auto)")
    w.add_argument("--seed", type=int, default=0, help="plant noise seed")
    w.add_argument("--cal", metavar="FILE.toml", help="calibration to start from")
    w.add_argument("--plant", metavar="FILE.toml",
                   help="plant parameter file (`hil plant-params winch --toml` writes one)")
    w.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override in every experiment's run")


def _add_image(sub: argparse._SubParsersAction) -> None:
    from canlayer.image import IMAGE_KINDS, TARGET_IDS

    p = sub.add_parser("image", help="calibration images: build one from a calibration file, "
                                     "show what one holds")
    isub = p.add_subparsers(dest="image_cmd", required=True, metavar="COMMAND",
                            parser_class=_Parser)
    b = isub.add_parser("build", help="build an image from a calibration file")
    b.add_argument("--target", required=True, help=f"the ECU: {', '.join(TARGET_IDS)}")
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


def _add_uds_bus(p: argparse.ArgumentParser, targets: list[str]) -> None:
    """The options ``hil flash`` and ``hil diag`` share: the target and the bus of its ECU."""
    from canlayer.transport import TRANSPORTS
    from hil.diag import MAX_P2_MS, P2_CLIENT_MS, REQUEST_TIMEOUT_S

    p.add_argument("--target", required=True, metavar="TARGET",
                   help=f"the ECU: {', '.join(targets)}")
    p.add_argument("--transport", default="auto",
                   help=f"{', '.join(TRANSPORTS)} (default auto): the bus of the running ECU")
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


def _add_flash(sub: argparse._SubParsersAction) -> None:
    from canlayer.image import TARGET_IDS

    p = sub.add_parser("flash", help="download a calibration image into a running ECU over "
                                     "UDS, then check that it booted it")
    _add_uds_bus(p, list(TARGET_IDS))
    p.add_argument("--image", required=True, metavar="FILE", help="image (`hil image build`)")
    p.add_argument("--key", metavar="FILE",
                   help="key file the seed/key secret comes from (default keys/dev.key)")


def _add_diag(sub: argparse._SubParsersAction, targets: dict) -> None:
    from hil.diag import FIXED_BY_NAME, LIVE_WORD

    p = sub.add_parser("diag", help="workshop tool: read DIDs and live values, read and clear "
                                    "DTCs over UDS")
    _add_uds_bus(p, sorted(targets))
    dsub = p.add_subparsers(dest="diag_cmd", required=True, metavar="COMMAND",
                            parser_class=_Parser)
    dsub.add_parser("read-dtc", help="DTCs with status, first occurrence and freeze value")
    dsub.add_parser("clear-dtc", help="clear every DTC (14 FFFFFF)")
    r = dsub.add_parser("read", help="read data identifiers (22)")
    r.add_argument("dids", nargs="+", metavar="DID",
                   help=f"a number (0xF189), {', '.join(FIXED_BY_NAME)}, {LIVE_WORD} (every "
                        "live signal) or a live signal (ETB_STATUS.PositionPct)")


def _add_ecu(sub: argparse._SubParsersAction, targets: dict) -> None:
    from canlayer.transport import TRANSPORTS

    p = sub.add_parser("ecu", help="one ECU alone on a bus, in real time, for a flash or "
                                   "diagnostic tool (no plant: INIT, actuator off)")
    p.add_argument("--target", required=True, choices=sorted(targets))
    p.add_argument("--transport", default="unix", help=f"{', '.join(TRANSPORTS)} (default unix)")
    p.add_argument("--channel", required=True, help="the bus channel the tools join")
    p.add_argument("--nvm", default="nvm", metavar="DIR",
                   help="the ECU's non-volatile memory, DIR/<target>/, kept between starts "
                        "(default ./nvm)")
    p.add_argument("--key", dest="key_file", metavar="FILE", default=None,
                   help="project key (default keys/dev.key)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="calibration override used when no valid image boots")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--allow-downgrade", action="store_true",
                   help="accept an image older than the active one")


def _add_plot_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot-compare", help="two winch runs of one reference side by side "
                                            "(the paper's Figs. 6 and 7, PID | MPC): "
                                            "reference and response, error, their std")
    p.add_argument("run_a", metavar="RUN_PID", help="a winch run folder (hil run winch --out "
                                                    "DIR): the left column")
    p.add_argument("run_b", metavar="RUN_MPC", help="another run of the same reference (--set "
                                                    "winch_controller=mpc): the right column")
    p.add_argument("--out", default="out/pid_vs_mpc.png", metavar="FILE.png",
                   help="the PNG to write (default out/pid_vs_mpc.png)")


def _add_campaign(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="test campaigns: scenario suites from a TOML file, "
                                        "with verdicts, results.json and junit.xml")
    csub = p.add_subparsers(dest="campaign_cmd", required=True, metavar="COMMAND",
                            parser_class=_Parser)
    r = csub.add_parser("run", help="run every scenario of a campaign file (exit 0: all "
                                    "passed, 1: one failed or errored, 2: bad input, 130: "
                                    "interrupted)")
    lst = csub.add_parser("list", help="the scenarios a campaign file expands to")
    rep = csub.add_parser("report", help="(re)write DIR/report.html from DIR/results.json")
    rep.add_argument("dir", metavar="DIR", help="a campaign's output directory (hil campaign "
                                                "run FILE --out DIR)")
    for q in (r, lst):
        q.add_argument("file", metavar="FILE.toml", help="campaign file (campaigns/*.toml)")
        q.add_argument("--only", action="append", default=[], metavar="GROUP",
                       help="only the scenarios of this [[scenario]] entry (or this expanded "
                            "name); repeatable")
        q.add_argument("--limit", type=int, default=None, metavar="N",
                       help="only the first N scenarios (after --only)")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="output directory: results.json, results.jsonl, junit.xml, "
                        "scenarios/<name>/")
    r.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="scenarios run at once on this machine (default: the CPU count)")
    r.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask distributed cluster (tcp://HOST:8786): one task per "
                        "scenario; DIR must be a path every worker sees")
    r.add_argument("--timeout-s", type=float, default=None, metavar="S",
                   help="kill a scenario after S s of wall time (default: its timeout_s, "
                        "else 60 + 20 x its duration)")


def _cmd_campaign(args: argparse.Namespace) -> int:
    import math

    from hil.campaign.model import CampaignError, load_campaign

    if args.campaign_cmd == "report":
        from hil.campaign.html import cmd_report

        return cmd_report(args)
    if args.limit is not None and args.limit < 1:
        raise CampaignError(f"bad --limit {args.limit}: an integer >= 1 expected")
    camp = load_campaign(args.file).select(args.only, args.limit)
    if args.campaign_cmd == "list":
        for s in camp.scenarios:
            print(f"{s.group:24s} {s.name}")
        print(f"{len(camp.scenarios)} scenarios", file=sys.stderr)
        return 0
    from hil.campaign.run import print_summary, run_campaign

    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1:
        raise CampaignError(f"bad --jobs {jobs}: an integer >= 1 expected")
    if args.timeout_s is not None and not (math.isfinite(args.timeout_s)
                                           and args.timeout_s > 0):
        raise CampaignError(f"bad --timeout-s {args.timeout_s!r}: seconds > 0 expected")
    if args.scheduler is not None and not args.scheduler.strip():
        raise CampaignError("bad --scheduler '': an address (tcp://HOST:8786) expected")
    out = Path(args.out)
    results = run_campaign(camp, out, jobs, args.scheduler, args.timeout_s)
    from hil.campaign.html import write_html

    report = write_html(results, out)
    print_summary(results, out, sys.stdout)
    print(f"report: {report}")
    t = results["totals"]
    return 0 if t["passed"] == t["scenarios"] else 1


def _cmd_plot_compare(args: argparse.Namespace) -> int:
    from hil.winch.plot import plot_compare

    fig = plot_compare(Path(args.run_a), Path(args.run_b), Path(args.out))
    titles = "; ".join(ax.get_title("left") for ax in fig.axes if ax.get_title("left"))
    print(f"wrote {args.out} ({titles})")
    return 0


def _cmd_ecu(args: argparse.Namespace) -> int:
    from hil.config import MAX_DURATION_S, RunConfig, RunError, parse_sets
    from hil.ecu import run_ecu

    if args.duration is not None and not 0 < args.duration <= MAX_DURATION_S:
        raise RunError(f"bad --duration {args.duration!r}: seconds > 0 and at most "
                       f"{MAX_DURATION_S} expected")
    key = RunConfig(target=args.target, key_file=args.key_file).key()
    return run_ecu(args.target, args.transport, args.channel, args.nvm, key,
                   parse_sets(args.sets), args.duration, args.allow_downgrade)


def _cmd_characterize(args: argparse.Namespace, target) -> int:  # type: ignore[no-untyped-def]
    from hil.calfile import cal_option, plant_option
    from hil.config import RunError, parse_sets
    from hil.identify import IdentifyConfig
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
    icfg = IdentifyConfig(target="winch", out=str(out), transport=args.transport,
                          seed=args.seed, cal=cal, cal_file=args.cal, sets=sets,
                          run_fields=run_fields)
    r = run_characterize(args.experiment, icfg,
                         lambda line: print(line, file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2))
    print(f"results in {out}/ (characterize.json, *.png, runs/"
          f"{', calibration.toml' if r['measured_calibration'] else ''})", file=sys.stderr)
    return 0


def _interrupt(signum, frame):  # type: ignore[no-untyped-def]
    raise KeyboardInterrupt  # SIGTERM before a run has its own handlers: the same as Ctrl-C


# What a command imports before it starts anything (most of the start-up time: cantools,
# python-can, numpy, the targets).
STARTUP_MODULES = ("hil.targets", "hil.config", "hil.runner", "hil.calfile", "hil.identify",
                   "hil.etb.identify", "hil.system", "hil.winch.characterize", "hil.image",
                   "hil.diag", "hil.flash")


def _import_startup_modules() -> None:
    """Import :data:`STARTUP_MODULES` with SIGINT and SIGTERM held, and deliver a signal that
    came meanwhile once they are in (it then raises the KeyboardInterrupt :func:`main`
    handles). Why: a KeyboardInterrupt raised while C code runs an import can come out as
    another exception: CPython turned one inside ssl's ``from _ssl import RAND_egd`` (an
    ImportError on its way) into ``TypeError: expected a message argument``, a traceback
    instead of exit status 130. No child exists yet, so none inherits the held mask."""
    import importlib

    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        for name in STARTUP_MODULES:
            importlib.import_module(name)
        from hil.targets import TargetError, registry

        try:
            registry()  # imports the target modules ($HIL_TARGETS too)
        except TargetError:
            pass  # said again, in one line, by _main
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 done; 1 the run started but failed; 2 bad input; 130 interrupted
    (SIGINT or SIGTERM, at any moment from here on: before this line runs, while the Python
    interpreter itself starts, Python's own defaults apply)."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        _import_startup_modules()
        status = _main(argv)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        status = 130
    if status == 130:
        _ignore_signals()
    return status


def entry() -> None:
    """The ``hil`` command (and ``python -m hil.cli``): :func:`main`, then exit with its status.

    Interrupted (130), it leaves with ``os._exit`` once its output is flushed (everything was
    stopped and cleaned up by then). Why: a KeyboardInterrupt that lands while C code runs
    Python source through ``PyRun_*`` (some imports do) sets CPython's "unhandled
    KeyboardInterrupt" flag even when our handler catches it, and a normal exit then kills the
    process with SIGINT (status -2 instead of 130); seen about once in 20 signals at start-up."""
    status = main()
    if status == 130:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(130)
    sys.exit(status)


def _ignore_signals() -> None:
    """Interrupted and about to exit 130: a second Ctrl-C (or a signal still on its way) must
    not turn the exit status into death by signal. Python puts the default action back on
    handled signals when it finalises; an ignored signal stays ignored."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def _main(argv: list[str] | None) -> int:
    from hil.targets import TargetError, registry  # an interrupt here goes to main()

    try:
        targets = registry()
    except TargetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    parser = _Parser(prog="hil", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    _add_run(sub, targets)
    _add_identify(sub)
    _add_characterize(sub)
    _add_image(sub)
    _add_flash(sub)
    _add_diag(sub, targets)
    _add_ecu(sub, targets)
    _add_plot_compare(sub)
    from hil.logtools import add_parser as _add_log

    _add_log(sub, _Parser)
    _add_campaign(sub)
    from hil.replay import add_parser as _add_replay

    _add_replay(sub)
    b = sub.add_parser("bench", help="benchmark: lockstep speed, tick cost, realtime jitter")
    b.add_argument("--duration", type=float, default=10.0, help="lockstep run length (s)")
    b.add_argument("--realtime-duration", type=float, default=60.0, help="realtime run (s)")
    b.add_argument("--out", default="out/bench")
    b.add_argument("--rt", default="both", choices=("both", "auto", "off"),
                   help="realtime run with the real-time means (auto), without (off), or "
                        "one of each (both, default)")
    # the choices are hil.benchmark.BENCH_ONLY (not imported here: hil's start-up stays light;
    # tests/platform/test_cli.py holds the two equal)
    b.add_argument("--only", default="all",
                   choices=("all", "winch-tick", "winch-realtime", "realtime", "host-floor"),
                   help="winch-tick: only the winch's firmware tick, PID against MPC, in this "
                        "process (seconds); winch-realtime: only the winch in real time, PID "
                        "then MPC, for --realtime-duration each; host-floor: only a bare 1 ms "
                        "loop on each node's CPU (what the host alone gives); realtime: the "
                        "host floor and the throttle's realtime runs (--rt); all: every part "
                        "(default)")
    b.add_argument("--winch-duration", type=float, default=None,
                   help="simulated s of the winch's tick cost, per controller (default 30: "
                        "the heave prediction runs from 12.8 s on)")
    bd = sub.add_parser("bound", help="time-optimal 10-90 %% rise time of a throttle step")
    bd.add_argument("--from-pct", type=float, default=10.0)
    bd.add_argument("--to-pct", type=float, default=80.0)
    bd.add_argument("--duty-max", type=float, default=0.9)
    bl = sub.add_parser("busload", help="bus load of a target's DBCs at 1 Mbit/s")
    bl.add_argument("target", nargs="?", default="etb",
                    choices=sorted(targets) + systems(targets))
    bl.add_argument("--can-fd", type=float, default=0.0, metavar="MBIT_S",
                    help="CAN FD with bit-rate switch, data phase MBIT_S Mbit/s (0: classic)")
    bl.add_argument("--secoc", action="store_true",
                    help="the bus with authenticated frames (SecOC: 16-byte CAN FD frames; "
                         "needs --can-fd)")
    for cmd, what, toml_help in (
            ("params", "calibration", "the full default calibration as a TOML file (for --cal)"),
            ("plant-params", "plant", "the full default plant as a TOML file (for hil run "
                                      "--plant)")):
        pp = sub.add_parser(cmd, help=f"list a target's {what} parameters, by group")
        pp.add_argument("target", nargs="?", default="etb", choices=sorted(targets))
        pp.add_argument("--toml", action="store_true", help=f"print {toml_help}")
        pp.add_argument("--json", action="store_true",
                        help="print them as a JSON list (name, kind, default, unit, lo, hi, "
                             "choices, group, doc)")
    args = parser.parse_args(argv)
    try:
        return _dispatch(args, targets)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `hil params | head`
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - user-facing: one line, no traceback
        from canlayer.dbc import DbcError
        from hil.config import RunError

        if isinstance(exc, RunError | DbcError):
            print(f"error: {exc}", file=sys.stderr)
            return getattr(exc, "exit_status", 2)
        raise


def _dispatch(args: argparse.Namespace, targets: dict) -> int:
    if args.cmd == "run":
        if "+" in args.target:
            return _cmd_run_system(args)
        return _cmd_run(args, targets[args.target])
    if args.cmd == "characterize":
        return _cmd_characterize(args, targets[args.target])
    if args.cmd == "identify":
        return _cmd_identify(args, targets["winch" if args.experiment == "winch" else "etb"])
    if args.cmd == "image":
        from hil.image import cmd_build, cmd_show

        return cmd_build(args) if args.image_cmd == "build" else cmd_show(args)
    if args.cmd == "flash":
        from hil.flash import cmd_flash

        return cmd_flash(args)
    if args.cmd == "diag":
        from hil.diag import cmd_diag

        return cmd_diag(args)
    if args.cmd == "ecu":
        return _cmd_ecu(args)
    if args.cmd == "plot-compare":
        return _cmd_plot_compare(args)
    if args.cmd == "log":
        from hil.logtools import cmd_log

        return cmd_log(args)
    if args.cmd == "campaign":
        return _cmd_campaign(args)
    if args.cmd == "replay":
        from hil.replay import cmd_replay

        return cmd_replay(args)
    if args.cmd == "bench":
        from hil.benchmark import WINCH_TICK_S, run_bench
        from hil.config import MAX_DURATION_S, RunError

        if args.winch_duration is None:
            args.winch_duration = WINCH_TICK_S
        for flag, value in (("--duration", args.duration),
                            ("--realtime-duration", args.realtime_duration),
                            ("--winch-duration", args.winch_duration)):
            if not 0 < value <= MAX_DURATION_S:
                raise RunError(f"bad {flag} {value!r}: seconds > 0 and at most "
                               f"{MAX_DURATION_S} expected")

        print(json.dumps(run_bench(args.duration, args.realtime_duration, args.out, args.rt,
                                   args.only, args.winch_duration), indent=2))
        return 0
    if args.cmd == "bound":
        from hil.config import RunError
        from plant_emulator.etb.time_optimal import time_optimal_step

        for flag, pct in (("--from-pct", args.from_pct), ("--to-pct", args.to_pct)):
            if not 0.0 <= pct <= 100.0:
                raise RunError(f"bad {flag} {pct!r}: percent of travel 0..100 expected")
        if args.from_pct == args.to_pct:
            raise RunError("--from-pct and --to-pct are equal: no step")
        if not 0.0 < args.duty_max <= 1.0:
            raise RunError(f"bad --duty-max {args.duty_max!r}: a duty cycle in (0, 1] expected")
        try:
            r = time_optimal_step(from_pct=args.from_pct, to_pct=args.to_pct,
                                  duty_limit=args.duty_max)
        except ValueError as exc:
            raise RunError(f"no time-optimal step: {exc}") from None
        r.pop("run", None)
        print(json.dumps(r, indent=2))
        return 0
    if args.cmd == "busload":
        from canlayer.busload import bus_load_from_dbc

        names = args.target.split("+")
        spec = targets[names[0]].bus_spec([targets[n] for n in names[1:]])
        fd = fd_bitrate(args.can_fd)
        bus = f"CAN FD 1/{fd / 1e6:g} Mbit/s" if fd else "1 Mbit/s"
        if args.secoc:
            from canlayer.image import DEV_KEY_PATH, load_key
            from hil.config import RunError

            if not fd:
                raise RunError("--secoc needs --can-fd MBIT_S: the secured frames are 16 bytes")
            spec = spec.secured(load_key(DEV_KEY_PATH), 0)  # the key changes no length
            bus += " with SecOC"
        for lockstep in (True, False):
            r = bus_load_from_dbc(spec, lockstep=lockstep, fd_data_bitrate=fd)
            print(f"{'lockstep' if lockstep else 'realtime'}: {r['total_pct']:.2f} % "
                  f"worst case at {bus}")
        return 0
    if args.cmd in ("params", "plant-params"):
        import shutil

        from hil.config import RunError

        what = "calibration" if args.cmd == "params" else "plant"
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
    return 2


def _cmd_run(args: argparse.Namespace, target) -> int:  # type: ignore[no-untyped-def]
    from hil.config import RunConfig, parse_sets
    from hil.runner import run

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


def _cmd_identify(args: argparse.Namespace, target) -> int:  # type: ignore[no-untyped-def]
    from hil.calfile import cal_option, plant_option
    from hil.config import RunError, parse_sets
    from hil.etb.identify import run_identify
    from hil.identify import IdentifyConfig
    from hil.winch.identify import run_identify as run_identify_winch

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

    r = (run_identify_winch if target.name == "winch" else run_identify)(args.experiment, icfg,
                                                                          progress)
    width = max(len(k) for k in r["identified"])
    print(f"{'value':{width}s} {'identified':>12s} {'true':>12s} {'error %':>8s}")
    for key, e in r["identified"].items():
        err = "-" if e["error_pct"] is None else f"{e['error_pct']:+.1f}"
        true = "-" if e["true"] is None else f"{e['true']:.5g}"
        note = ("  (not resolvable: <= {:.3g})".format(e["upper_bound"])
                if e.get("resolvable") is False else "")
        print(f"{key:{width}s} {e['value']:12.5g} {true:>12s} {err:>8s}{note}")
    png = "identify.png, " if target.name == "etb" else ""
    print(f"results in {out}/ (identified.json, calibration.toml, {png}runs/); "
          f"hil run {target.name} --cal {out}/calibration.toml runs with it")
    return 0


if __name__ == "__main__":
    entry()
