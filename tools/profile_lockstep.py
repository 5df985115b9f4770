"""Where a lockstep tick's CPU time goes, without any bus: ECU and plant in one thread.

Why: a lockstep run ping-pongs every tick between the plant and the ECU process, so its speed is
the sum of both nodes' per-tick work plus the transport. This script removes the transport and
measures the rest, the same loop the drivers run (``hil/run/drivers.py``) with frames passed
directly::

    for k in range(n):
        for m in plant.tx_frames(k):
            if ecu.on_frame(m):
                for o in ecu.tick():
                    plant.on_frame(o, k)
        plant.integrate(k)

Three passes, each on fresh objects:

1. clean: no instrumentation, wall time per tick (the honest total);
2. split: per-phase timers (ECU firmware tick, ECU adapter, plant step, plant adapter, codec,
   ``can.Message`` construction); the timers add some overhead, so the parts sum to a bit more
   than the clean total;
3. cProfile: top functions by cumulative and by total time.

    python tools/profile_lockstep.py [--duration 5] [--profile track] [--top 25] [--framelog]

``--framelog`` also writes the plant's candump log (to a temporary file), as the plant
process does in a real run.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from canlayer.framelog import FrameLog  # noqa: E402
from hil.etb.profile import build_etb, clean_pass, split_pass  # noqa: E402
from hil.run.inprocess import run_loop  # noqa: E402


def profile_pass(profile: str, duration_s: float, top: int,
                 framelog: bool) -> tuple[str, str]:
    ecu, plant = build_etb(profile, duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        log = FrameLog(Path(tmp) / "frames.log", "prof", True) if framelog else None
        pr = cProfile.Profile()
        pr.enable()
        run_loop(ecu, plant, log)
        pr.disable()
        if log is not None:
            log.close()
    tables = []
    for key in ("cumulative", "tottime"):
        buf = io.StringIO()
        st = pstats.Stats(pr, stream=buf)
        st.strip_dirs().sort_stats(key).print_stats(top)
        tables.append(buf.getvalue())
    return tables[0], tables[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    ap.add_argument("--profile", default="track")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--repeat", type=int, default=3, help="clean passes (best is reported)")
    ap.add_argument("--framelog", action="store_true", help="also write the candump log")
    args = ap.parse_args(argv)

    clean_us = clean_pass(args.profile, args.duration, args.repeat, args.framelog)
    with tempfile.TemporaryDirectory() as tmp:
        log = FrameLog(Path(tmp) / "frames.log", "prof", True) if args.framelog else None
        split = split_pass(args.profile, args.duration, log)
        if log is not None:
            log.close()
    by_cum, by_tot = profile_pass(args.profile, args.duration, args.top, args.framelog)

    print(f"== cProfile, {args.profile} {args.duration:g} s, top {args.top} by cumulative time")
    print(by_cum)
    print(f"== cProfile, top {args.top} by total (own) time")
    print(by_tot)

    ecu_us = split["ecu_firmware_tick"]["us_per_tick"]
    codec_us = sum(split[k]["us_per_tick"] for k in ("codec_encode", "codec_decode"))
    plant_us = split["plant_physics"]["us_per_tick"] + split["plant_trace"]["us_per_tick"]
    print(f"== us per simulated tick ({args.profile}, {args.duration:g} s, python "
          f"{sys.version.split()[0]}, {os.cpu_count()} cpus)")
    print(f"clean loop (no instrumentation, best of {args.repeat}): {clean_us:8.2f} us/tick "
          f"-> single-process compute bound {1000.0 / clean_us:5.2f}x realtime")
    print(f"{'category':24s} {'us/tick':>9s} {'calls/tick':>11s}")
    for k, v in split.items():
        print(f"{k:24s} {v['us_per_tick']:9.2f} {v['calls_per_tick']:11.2f}")
    print(f"summary: ECU tick {ecu_us:.2f} us | plant step {plant_us:.2f} us "
          f"(physics {split['plant_physics']['us_per_tick']:.2f}) | codec {codec_us:.2f} us | "
          f"can.Message {split['can_message']['us_per_tick']:.2f} us | adapters "
          f"{split['ecu_adapter']['us_per_tick'] + split['plant_adapter']['us_per_tick']:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
