"""The ECU state machine's states, shared by every target (the one definition in the firmware).

Every ECU reports its state in the ``EcuState`` signal of its status frame; the DBC's value table
for that signal names the same values (``tests/platform/test_states.py`` checks every target's
DBC against this table), and the bench side (plant trace, metrics, plots) reads the names from
the DBC, never from a copy.

* INIT: waiting for ``init_valid_ms`` of valid inputs; outputs off.
* RUN: closed-loop control.
* LIMP: latched safe state until reset: outputs off (throttle: H-bridge off, the spring returns
  the plate to limp-home).
"""
# fxp: tick

from __future__ import annotations

STATE_INIT = 0
STATE_RUN = 1
STATE_LIMP = 2
STATE_NAMES = {STATE_INIT: "INIT", STATE_RUN: "RUN", STATE_LIMP: "LIMP"}
