"""One definition of the ECU states: firmware/common/states.py, mirrored by every target's DBC
value table of its ``EcuState`` signal (which the bench side reads names from)."""

from __future__ import annotations

import pytest

from firmware.common.states import STATE_NAMES
from hil.run.results import ecu_states
from hil.targets import registry


@pytest.mark.parametrize("name", sorted(registry()))
def test_every_targets_dbc_names_the_firmware_states(name: str) -> None:
    target = registry()[name]
    assert ecu_states(target, target.bus_spec()) == {v: k for k, v in STATE_NAMES.items()}
