"""The electronic throttle body ECU (seed: throttle-by-wire-adaptive-friction).

``ECU`` is the firmware half of the ``etb`` target: the DBC node ``ETB_ECU`` of ``dbc/etb.dbc``,
the application (``app.py``), its calibration (``calibration.py``), its blocks (``blocks.py``)
and its signal map (``signals.py``).
"""

from __future__ import annotations

from firmware.etb.app import DTC_INFO, EtbApp
from firmware.etb.calibration import PARAMS, build_calibration
from firmware.etb.signals import SIGNAL_MAP
from firmware.node import EcuDefinition

ECU = EcuDefinition(
    target="etb",
    node="ETB_ECU",
    dbc_files=("etb.dbc",),
    app_class=EtbApp,
    params=PARAMS,
    build_calibration=build_calibration,
    signal_map=SIGNAL_MAP,
    dtc_info=DTC_INFO,
    status_state=("ETB_STATUS", "EcuState"),
    image_id=1,
)
