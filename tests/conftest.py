"""Shared test set-up: the width-checked mode on, helpers importable from every test folder, an
own unixcan directory per test."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

# The suite runs the tick code in the width-checked mode (canlayer/checked.py), child processes
# included (they inherit the variable). It must be set before canlayer/firmware are imported.
os.environ.setdefault("HIL_FXP_CHECK", "1")

import pytest  # noqa: E402

# A shell without job control starts a background command (`cmd &`, nohup) with SIGINT ignored,
# and an ignored signal stays ignored across exec: every hil child the tests start would then
# ignore the Ctrl-C that the signal tests send. Give the suite, and so its children, the
# default Ctrl-C, whoever started it.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))  # hilrun, ecubench, dummy_target


@pytest.fixture(autouse=True)
def _own_can_dir(tmp_path, monkeypatch):
    """Every test gets its own unixcan base directory: tests never share a bus."""
    monkeypatch.setenv("HIL_CAN_DIR", str(tmp_path / "can"))
