"""Shared test set-up: helpers importable from every test folder, an own unixcan directory per
test, and the ETB ECU bench (a real ECU fed by ``canlayer.tester.BusTester``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))  # hilrun, ecubench, dummy_target


@pytest.fixture(autouse=True)
def _own_can_dir(tmp_path, monkeypatch):
    """Every test gets its own unixcan base directory: tests never share a bus."""
    monkeypatch.setenv("HIL_CAN_DIR", str(tmp_path / "can"))
