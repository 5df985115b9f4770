"""``hil campaign run|list|report``: test campaigns."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil.cli.common import Parser


def add_parser(sub: argparse._SubParsersAction, targets: Mapping[str, Any]) -> None:
    p = sub.add_parser("campaign", help="test campaigns: scenario suites from a TOML file, "
                                        "with verdicts, results.json and junit.xml")
    csub = p.add_subparsers(dest="campaign_cmd", required=True, metavar="COMMAND",
                            parser_class=Parser)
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
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args: argparse.Namespace, targets: Mapping[str, Any]) -> int:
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
