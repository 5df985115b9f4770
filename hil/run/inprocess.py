"""The lockstep loop without a bus: plant and ECU in one thread, frames handed over directly.

The same order as the lockstep drivers (``hil/run/drivers.py``): per tick the plant's frames, the
ECU's tick on the sync frame, its frames back to the plant, then the plant integrates. It gives
the frames a ``virtual`` lockstep run gives; tools use it to profile the nodes and to sweep
calibrations quickly.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from canlayer.framelog import FrameLog
from firmware.node import EcuNode, make_ecu
from hil.targets import Target
from plant_emulator.faults import Fault
from plant_emulator.node import PlantNode


def build(target: Target, profile: str, duration_s: float, seed: int = 0,
          overrides: Mapping[str, Any] | None = None,
          faults: list[Fault] | None = None,
          plant: Mapping[str, Any] | None = None) -> tuple[EcuNode, PlantNode]:
    """The two nodes of a lockstep run; ``overrides`` the calibration's, ``plant`` the plant's
    parameters (a plant file's values: ``PlantDefinition.resolve_plant``)."""
    spec = target.bus_spec()
    setpoints = target.make_profile(profile, duration_s, seed)
    ecu = make_ecu(target.ecu, spec, overrides)
    bench = target.plant.build_bench(spec, setpoints, seed, plant)
    return ecu, PlantNode(target.plant, spec, bench, setpoints, faults or [], lockstep=True)


def run_loop(ecu: EcuNode, plant: PlantNode, log: FrameLog | None = None) -> int:
    """Run every tick of ``plant``; returns the number of ticks."""
    n = plant.n_ticks
    for k in range(n):
        for m in plant.tx_frames(k):
            if log is not None:
                log.tx(m, k)
            if ecu.on_frame(m):
                for o in ecu.tick():
                    if log is not None:
                        log.rx(o, k)
                    plant.on_frame(o, k)
                if ecu.after_tick is not None:
                    ecu.after_tick(None)  # (not timed here)
        plant.integrate(k)
    return n
