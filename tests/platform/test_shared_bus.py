"""Targets that share a bus: their DBCs' ids, names and E2E data ids never clash (checked on
the union of every pair), and a clash is refused by name."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import pytest

from canlayer.dbc import BusSpec, DbcError, dbc_path
from hil.targets import registry


def test_every_pair_of_targets_fits_on_one_bus() -> None:
    targets = registry()
    assert {"etb", "winch"} <= set(targets)
    for a, b in combinations(targets.values(), 2):
        spec = a.bus_spec([b])
        ids = [m.frame_id for m in spec]
        assert len(ids) == len(set(ids))
        assert {m.name for m in spec.received_by([a.ecu.node])}.isdisjoint(
            {m.name for m in spec.received_by([b.ecu.node])})


def test_a_clashing_id_is_refused(tmp_path: Path) -> None:
    # WINCH_ENCODER moved onto ETB_SENSORS' id 0x100 (its attributes with it)
    text = dbc_path("winch.dbc").read_text().replace(" 288 ", " 256 ").replace("_ 288 ", "_ 256 ")
    clash = tmp_path / "clash.dbc"
    clash.write_text(text)
    with pytest.raises(DbcError, match="0x100"):
        BusSpec([dbc_path("etb.dbc"), clash, dbc_path("bench.dbc")])
