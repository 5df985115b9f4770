"""Round-trip latency of the unixcan transport between two processes, as JSON.

Why: the ECU/plant lockstep loop runs at 1 kHz with several frames per millisecond, so the
per-frame cost of the inter-process transport bounds how fast the bench can run. This measures a
ping-pong (one frame each way) between this process and a child process:

    python tools/bench_transport.py [--count 5000] [--channel bench0]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import can

PING_ID, PONG_ID, STOP_ID = 0x100, 0x101, 0x7FF
WARMUP = 200


def pong(channel: str) -> None:
    """Child side: echo every ping back until the stop frame arrives."""
    with can.Bus(interface="unixcan", channel=channel) as bus:
        print("ready", flush=True)
        reply = can.Message(arbitration_id=PONG_ID, is_extended_id=False, data=bytes(8))
        while True:
            msg = bus.recv(10.0)
            if msg is None or msg.arbitration_id == STOP_ID:
                return
            reply.data = msg.data
            bus.send(reply)


def ping(bus: can.BusABC, count: int) -> list[float]:
    """Parent side: ``count`` timed round trips; returns microseconds per round trip."""
    rtts: list[float] = []
    msg = can.Message(arbitration_id=PING_ID, is_extended_id=False, data=bytes(8))
    for i in range(count + WARMUP):
        msg.data = i.to_bytes(8, "little")
        t0 = time.perf_counter_ns()
        bus.send(msg)
        reply = bus.recv(10.0)
        t1 = time.perf_counter_ns()
        if reply is None or reply.data != msg.data:
            raise RuntimeError(f"round trip {i}: no or wrong reply ({reply})")
        if i >= WARMUP:
            rtts.append((t1 - t0) / 1000.0)
    return rtts


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def run(count: int, channel: str) -> dict[str, object]:
    """Start the pong child, run the ping loop and summarise."""
    env = dict(os.environ)
    child = subprocess.Popen(
        [sys.executable, __file__, "--pong", "--channel", channel],
        stdout=subprocess.PIPE,
        env=env,
        text=True,
    )
    try:
        assert child.stdout is not None
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("pong process did not start")
        with can.Bus(interface="unixcan", channel=channel) as bus:
            rtts = ping(bus, count)
            bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    return {
        "transport": "unixcan",
        "round_trips": count,
        "median_us": round(statistics.median(rtts), 1),
        "p99_us": round(percentile(rtts, 0.99), 1),
        "max_us": round(max(rtts), 1),
        "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=5000)
    parser.add_argument("--channel", default="bench0")
    parser.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.pong:
        pong(args.channel)
        return
    if "HIL_CAN_DIR" in os.environ:
        print(json.dumps(run(args.count, args.channel), indent=2))
        return
    with tempfile.TemporaryDirectory(prefix="hilbench-") as tmp:  # private: a live bench is safe
        os.environ["HIL_CAN_DIR"] = tmp
        print(json.dumps(run(args.count, args.channel), indent=2))


if __name__ == "__main__":
    main()
