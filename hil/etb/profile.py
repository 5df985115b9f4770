"""Where a lockstep tick's time goes, without a bus: ECU and plant in one thread
(:mod:`hil.run.inprocess`), for ``hil bench`` and ``tools/profile_lockstep.py``.

* :func:`clean_pass`: the uninstrumented loop, best of a few: the single-process compute bound;
* :func:`split_pass`: per-phase timers (ECU firmware tick, ECU adapter, plant physics, plant
  trace, plant adapter, codec, ``can.Message``, frame log), each exclusive of the others; the
  timers add some overhead, so the parts sum to a bit more than the clean total.

A lockstep run across processes costs this plus the transport (system calls, wake-ups, the other
process's scheduling); ``hil bench`` reports the difference.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from canlayer.codec import FrameLayout
from canlayer.framelog import FrameLog
from firmware.node import EcuNode
from hil.etb import TARGET
from hil.run.inprocess import build, run_loop
from plant_emulator.node import PlantNode


def build_etb(profile: str, duration_s: float, seed: int = 0) -> tuple[EcuNode, PlantNode]:
    return build(TARGET, profile, duration_s, seed)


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


def split_pass(profile: str, duration_s: float,
               log: FrameLog | None) -> dict[str, dict[str, float]]:
    """Per-phase µs per tick. Codec and ``can.Message`` time is taken out of the phase it
    occurs in, so every category is exclusive; the ECU firmware tick is ``executive.tick()``."""
    ecu, plant = build_etb(profile, duration_s)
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
    can.Message = _timed(orig_msg, acc["can_message"], leaves)  # type: ignore[misc]  # nodes use it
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


def clean_pass(profile: str, duration_s: float, repeat: int, framelog: bool) -> float:
    """Best-of-``repeat`` µs per tick of the uninstrumented loop."""
    best = float("inf")
    for _ in range(repeat):
        ecu, plant = build_etb(profile, duration_s)
        with tempfile.TemporaryDirectory() as tmp:
            log = FrameLog(Path(tmp) / "frames.log", "prof", True) if framelog else None
            t0 = time.perf_counter_ns()
            n = run_loop(ecu, plant, log)
            dt = time.perf_counter_ns() - t0
            if log is not None:
                log.close()
        best = min(best, dt / n / 1e3)
    return best


