"""The emulated electronic throttle body: physics (``model.py``, ``params.py``), its binding to the
frames of ``dbc/etb.dbc`` (``bench.py``) and the time-optimal step bound (``time_optimal.py``).

``PLANT`` is the plant half of the ``etb`` target: the process plays the DBC nodes ``ETB_PLANT``
(the throttle body) and ``VEHICLE`` (the demand).
"""

from __future__ import annotations

from plant_emulator.etb.bench import FAULT_KINDS, EtbBench
from plant_emulator.etb.params import PLANT_PARAMS
from plant_emulator.node import PlantDefinition

PLANT = PlantDefinition(
    target="etb",
    nodes=("ETB_PLANT", "VEHICLE"),
    dbc_files=("etb.dbc",),
    make_bench=EtbBench,
    fault_kinds=FAULT_KINDS,
    fault_message="ETB_SENSORS",
    status_state=("ETB_STATUS", "EcuState"),
    params=PLANT_PARAMS,
)
