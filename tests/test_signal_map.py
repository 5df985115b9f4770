"""firmware.etb.signals.SIGNAL_MAP against dbc/etb.dbc: one entry per signal, formats agree."""

from __future__ import annotations

import ast
from fractions import Fraction
from pathlib import Path

import pytest

from firmware.etb import signals
from firmware.etb.signals import SIGNAL_MAP, FwSignal, signals_of
from hil.frames import load_dbc

DB = load_dbc()
DBC_SIGNALS = {(m.name, s.name): s for m in DB.messages for s in m.signals}


def test_table_and_dbc_list_the_same_signals() -> None:
    assert set(SIGNAL_MAP) - set(DBC_SIGNALS) == set(), "in SIGNAL_MAP but not in the DBC"
    assert set(DBC_SIGNALS) - set(SIGNAL_MAP) == set(), "in the DBC but not in SIGNAL_MAP"


@pytest.mark.parametrize("key", sorted(DBC_SIGNALS), ids="/".join)
def test_entry_matches_dbc(key: tuple[str, str]) -> None:
    sig = DBC_SIGNALS[key]
    fw = SIGNAL_MAP[key]
    assert sig.length == fw.bits
    assert sig.is_signed == fw.signed
    assert Fraction(sig.scale) == Fraction(1, 1 << fw.q), "factor must be 2**-q"
    assert sig.offset == 0
    lsb = Fraction(1, 1 << fw.q)
    assert Fraction(sig.minimum) == fw.lo_raw * lsb
    assert Fraction(sig.maximum) == fw.hi_raw * lsb
    width_lo = -(1 << (fw.bits - 1)) if fw.signed else 0
    width_hi = (1 << (fw.bits - 1)) - 1 if fw.signed else (1 << fw.bits) - 1
    assert width_lo <= fw.lo_raw <= fw.hi_raw <= width_hi


def test_variable_names_carry_their_format() -> None:
    for fw in SIGNAL_MAP.values():
        if fw.q:
            assert fw.var.endswith(f"_q{fw.q}"), fw
        else:
            assert not any(fw.var.endswith(f"_q{q}") for q in range(1, 32)), fw


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        (("ETB_SENSORS", "MotorCurrent"), FwSignal("i_motor_a_q10", 10, 16, True, -32768, 32767)),
        (("ETB_ACTUATION", "Duty"), FwSignal("duty_q15", 15, 16, True, -32768, 32767)),
        (("THROTTLE_DEMAND", "DemandPct"), FwSignal("demand_pct_q8", 8, 16, False, 0, 25600)),
        (("ETB_STATUS", "PositionPct"), FwSignal("pos_pct_q8", 8, 16, True, -32768, 32767)),
        (("ETB_STATUS", "SetpointPct"), FwSignal("setpoint_pct_q8", 8, 16, True, -32768, 32767)),
        (("PLANT_AUX", "BatteryVoltage"), FwSignal("vbat_v_q8", 8, 16, False, 0, 65535)),
        (("ETB_SENSORS", "Tps1Raw"), FwSignal("tps1_adc_raw", 0, 12, False, 0, 4095)),
        (("ETB_SENSORS", "Tps2Raw"), FwSignal("tps2_adc_raw", 0, 12, False, 0, 4095)),
        (("ETB_STATUS2", "CurrentFeedFwd"), FwSignal("i_ff_a_q10", 10, 16, True, -32768, 32767)),
        (("ETB_STATUS2", "CurrentFriction"), FwSignal("i_fric_a_q10", 10, 16, True, -32768, 32767)),
    ],
)
def test_named_entries(key: tuple[str, str], expected: FwSignal) -> None:
    assert SIGNAL_MAP[key] == expected


def test_signals_of_keeps_dbc_order() -> None:
    for m in DB.messages:
        assert tuple(name for name, _ in signals_of(m.name)) == tuple(s.name for s in m.signals)


def test_module_is_integer_only() -> None:
    """The firmware imports this table: no float literal, no true division."""
    tree = ast.parse(Path(signals.__file__).read_text())
    for node in ast.walk(tree):
        assert not (isinstance(node, ast.Constant) and isinstance(node.value, float)), node.lineno
        assert not isinstance(node, ast.Div), node.lineno
    for fw in SIGNAL_MAP.values():
        assert all(type(v) is int for v in (fw.q, fw.bits, fw.lo_raw, fw.hi_raw))
