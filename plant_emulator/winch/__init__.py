"""The emulated proportional-valve hydraulic winch: physics (``model.py``, ``params.py``) and its
binding to the frames of ``dbc/winch.dbc`` (``bench.py``).

``PLANT`` is the plant half of the ``winch`` target: the process plays the DBC nodes
``WINCH_PLANT`` (valve, motor, drum, encoder, load pin, pump) and ``VESSEL`` (the heave the
winch compensates, from the ship's motion reference unit).
"""

from __future__ import annotations

from plant_emulator.node import PlantDefinition
from plant_emulator.winch.bench import FAULT_KINDS, WinchBench
from plant_emulator.winch.params import PLANT_PARAMS

PLANT = PlantDefinition(
    target="winch",
    nodes=("WINCH_PLANT", "VESSEL"),
    dbc_files=("winch.dbc",),
    make_bench=WinchBench,
    fault_kinds=FAULT_KINDS,
    fault_message="WINCH_ENCODER",
    status_state=("WINCH_STATUS", "EcuState"),
    params=PLANT_PARAMS,
)
