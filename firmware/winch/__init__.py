"""The proportional-valve winch ECU for active heave compensation (seed:
proportional-valve-winch-heave-mpc).

``ECU`` is the firmware half of the ``winch`` target: the DBC node ``WINCH_ECU`` of
``dbc/winch.dbc``, the application (``app.py``), its calibration (``calibration.py``), its
blocks (``blocks.py``) and its signal map (``signals.py``).
"""

from __future__ import annotations

from firmware.node import EcuDefinition
from firmware.winch.app import DTC_INFO, WinchApp
from firmware.winch.calibration import PARAMS, build_calibration
from firmware.winch.signals import SIGNAL_MAP

ECU = EcuDefinition(
    target="winch",
    node="WINCH_ECU",
    dbc_files=("winch.dbc",),
    app_class=WinchApp,
    params=PARAMS,
    build_calibration=build_calibration,
    signal_map=SIGNAL_MAP,
    dtc_info=DTC_INFO,
    status_state=("WINCH_STATUS", "EcuState"),
    image_id=2,
)
