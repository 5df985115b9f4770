"""Where a lockstep tick's CPU time goes, without any bus: ECU and plant in one thread.

Why: a lockstep run ping-pongs every tick between the plant and the ECU process, so its speed is
the sum of both nodes' per-tick work plus the transport. This script removes the transport and
measures the rest, the same loop the drivers run (``hil/drivers.py``) with frames passed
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
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from canlayer.codec import FrameLayout  # noqa: E402
from canlayer.dbc import BusSpec  # noqa: E402
from canlayer.framelog import FrameLog  # noqa: E402
from firmware.node import EcuNode  # noqa: E402
from hil.inprocess import build, run_loop  # noqa: E402
from hil.targets import get_target  # noqa: E402
from plant_emulator.node import PlantNode  # noqa: E402

TARGET = get_target("etb")


def build_etb(spec: BusSpec, profile: str, duration_s: float,
              seed: int = 0) -> tuple[EcuNode, PlantNode]:
    return build(TARGET, profile, duration_s, seed)


# ---------------------------------------------------------------------------- timing split
class Acc:
    """Nanosecond accumulator for one category."""

    __slots__ = ("ns", "calls")

    def __init__(self) -> None:
        self.ns = 0
        self.calls = 0


def _timed(fn: Callable[..., Any], acc: Acc, leaves: Acc) -> Callable[..., Any]:
    """Wrap a leaf: its time goes to ``acc`` and to the shared ``leaves`` total (which the
    enclosing phase subtracts, so that categories are exclusive)."""
    clock = time.perf_counter_ns

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        r = fn(*args, **kwargs)
        dt = clock() - t0
        acc.ns += dt
        acc.calls += 1
        leaves.ns += dt
        return r

    return wrapper


def split_pass(frames: BusSpec, profile: str, duration_s: float,
               log: FrameLog | None) -> dict[str, dict[str, float]]:
    """Per-phase µs per tick. Codec and ``can.Message`` time is taken out of the phase it
    occurs in, so every category is exclusive; the ECU firmware tick is ``executive.tick()``."""
    ecu, plant = build_etb(frames, profile, duration_s)
    names = ("ecu_firmware_tick", "ecu_adapter", "plant_physics", "plant_trace",
             "plant_adapter", "codec_encode", "codec_decode", "can_message", "frame_log")
    acc = {n: Acc() for n in names}
    leaves = Acc()
    clock = time.perf_counter_ns

    # exclusive leaves: codec, Message construction, firmware tick, physics, frame log
    orig_enc, orig_dec = FrameLayout.pack, FrameLayout.unpack
    setattr(FrameLayout, "pack", _timed(orig_enc, acc["codec_encode"], leaves))  # noqa: B010
    setattr(FrameLayout, "unpack", _timed(orig_dec, acc["codec_decode"], leaves))  # noqa: B010
    orig_msg = can.Message
    msg_acc = acc["can_message"]

    def make_message(*args: Any, **kwargs: Any) -> can.Message:
        t0 = clock()
        m = orig_msg(*args, **kwargs)
        dt = clock() - t0
        msg_acc.ns += dt
        msg_acc.calls += 1
        leaves.ns += dt
        return m

    can.Message = make_message  # type: ignore[misc,assignment]  # the nodes use can.Message
    ex, phys = ecu.executive, plant.bench.plant
    ex.tick = _timed(ex.tick, acc["ecu_firmware_tick"], leaves)  # type: ignore[method-assign]
    phys.step_tick = _timed(phys.step_tick, acc["plant_physics"], leaves)  # type: ignore[method-assign]
    if log is not None:
        log.tx = _timed(log.tx, acc["frame_log"], leaves)  # type: ignore[method-assign]
        log.rx = _timed(log.rx, acc["frame_log"], leaves)  # type: ignore[method-assign]
    def phase(fn: Callable[..., Any], into: str) -> Callable[..., Any]:
        a = acc[into]

        def wrapper(*args: Any) -> Any:
            l0 = leaves.ns
            t0 = clock()
            r = fn(*args)
            a.ns += (clock() - t0) - (leaves.ns - l0)
            a.calls += 1
            return r

        return wrapper

    ecu.on_frame = phase(ecu.on_frame, "ecu_adapter")  # type: ignore[method-assign]
    ecu.tick = phase(ecu.tick, "ecu_adapter")  # type: ignore[method-assign]
    plant.tx_frames = phase(plant.tx_frames, "plant_adapter")  # type: ignore[method-assign]
    plant.on_frame = phase(plant.on_frame, "plant_adapter")  # type: ignore[method-assign]
    plant.integrate = phase(plant.integrate, "plant_trace")  # type: ignore[method-assign]
    try:
        t0 = clock()
        n = run_loop(ecu, plant, log)
        wall = clock() - t0
    finally:
        FrameLayout.pack = orig_enc  # type: ignore[method-assign]
        FrameLayout.unpack = orig_dec  # type: ignore[method-assign]
        can.Message = orig_msg  # type: ignore[misc]
    out = {k: {"us_per_tick": a.ns / n / 1e3, "calls_per_tick": a.calls / n}
           for k, a in acc.items()}
    out["instrumented_total"] = {"us_per_tick": wall / n / 1e3, "calls_per_tick": 1.0}
    return out


def clean_pass(frames: BusSpec, profile: str, duration_s: float, repeat: int,
               framelog: bool) -> float:
    """Best-of-``repeat`` µs per tick of the uninstrumented loop."""
    best = float("inf")
    for _ in range(repeat):
        ecu, plant = build_etb(frames, profile, duration_s)
        with tempfile.TemporaryDirectory() as tmp:
            log = FrameLog(Path(tmp) / "frames.log", "prof", True) if framelog else None
            t0 = time.perf_counter_ns()
            n = run_loop(ecu, plant, log)
            dt = time.perf_counter_ns() - t0
            if log is not None:
                log.close()
        best = min(best, dt / n / 1e3)
    return best


def profile_pass(frames: BusSpec, profile: str, duration_s: float, top: int,
                 framelog: bool) -> tuple[str, str]:
    ecu, plant = build_etb(frames, profile, duration_s)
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

    frames = TARGET.bus_spec()
    clean_us = clean_pass(frames, args.profile, args.duration, args.repeat, args.framelog)
    with tempfile.TemporaryDirectory() as tmp:
        log = FrameLog(Path(tmp) / "frames.log", "prof", True) if args.framelog else None
        split = split_pass(frames, args.profile, args.duration, log)
        if log is not None:
            log.close()
    by_cum, by_tot = profile_pass(frames, args.profile, args.duration, args.top, args.framelog)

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
