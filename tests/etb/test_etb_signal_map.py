"""firmware.etb.signals.SIGNAL_MAP against dbc/etb.dbc, and that the ECU really uses it: received
signals are read by its variable names, transmitted ones bound and saturated through it."""

from __future__ import annotations

import dataclasses
from fractions import Fraction

import pytest
from ecubench import EcuBench, etb_spec

from canlayer.dbc import DbcError
from firmware.common.signals import FwSignal
from firmware.etb import ECU
from firmware.etb.signals import SIGNAL_MAP
from firmware.node import make_ecu

SPEC = etb_spec()
ECU_MESSAGES = [m for m in SPEC if ECU.node in m.senders or ECU.node in m.receivers]
PAYLOAD = {(m.name, m.signal_names[i]): m for m in ECU_MESSAGES for i in m.payload_indices}


def test_map_lists_exactly_the_ecus_payload_signals() -> None:
    assert set(SIGNAL_MAP) == set(PAYLOAD)


@pytest.mark.parametrize("key", sorted(PAYLOAD), ids="/".join)
def test_entry_format_matches_the_dbc_scale(key: tuple[str, str]) -> None:
    sig = PAYLOAD[key].message.get_signal_by_name(key[1])
    fw = SIGNAL_MAP[key]
    assert Fraction(sig.scale) == Fraction(1, 1 << fw.q), "factor must be 2**-q"
    assert sig.offset == 0
    if fw.q:
        assert fw.var.endswith(f"_q{fw.q}"), fw
    else:
        assert not any(fw.var.endswith(f"_q{q}") for q in range(1, 32)), fw


def test_every_transmitted_variable_is_an_application_variable() -> None:
    app = EcuBench().app
    for (msg, _), fw in SIGNAL_MAP.items():
        if ECU.node in SPEC[msg].senders:
            assert isinstance(getattr(app, fw.var), int), fw.var


def test_a_wrong_format_in_the_map_is_refused_when_the_ecu_is_built() -> None:
    bad = dict(SIGNAL_MAP)
    bad[("ETB_ACTUATION", "Duty")] = FwSignal("duty_q15", 14)
    with pytest.raises(DbcError, match="Q14"):
        make_ecu(dataclasses.replace(ECU, signal_map=bad), SPEC)
    missing = {k: v for k, v in SIGNAL_MAP.items() if k != ("ETB_STATUS", "PositionPct")}
    with pytest.raises(DbcError, match="PositionPct has no firmware variable"):
        make_ecu(dataclasses.replace(ECU, signal_map=missing), SPEC)
    unknown = dict(SIGNAL_MAP)
    unknown[("ETB_STATUS", "PositionPct")] = FwSignal("no_such_pct_q8", 8)
    with pytest.raises(DbcError, match="no variable 'no_such_pct_q8'"):
        make_ecu(dataclasses.replace(ECU, signal_map=unknown), SPEC)


def test_transmit_reads_the_mapped_variables_and_saturates_to_the_dbc_range() -> None:
    b = EcuBench()
    b.to_run(40.0, ticks=40)  # tick 40 is a 10 ms tick
    app = b.app
    status = b.bus.find(b.step(40.0), "ETB_STATUS")
    assert status is not None
    assert status["PositionPct"] == app.pos_pct_q8 and status["EcuState"] == app.ecu_state
    # A variable beyond its signal's DBC range is clamped on the bus, and counted.
    tx = b.node.tx["ETB_STATUS"]
    app.pos_pct_q8 = 10**6
    values = tx.binding()
    assert values[SPEC["ETB_STATUS"].layout.index("PositionPct")] == 32767
    assert tx.binding.saturations == 1
