"""canlayer.codec: the fast raw codec must agree bit for bit with cantools on every message of the
bench's DBCs, and protected frames must pass cantools' own E2E (profile 5) check."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from cantools.autosar.end_to_end import check_profile5_crc
from ecubench import etb_spec
from hypothesis import given
from hypothesis import strategies as st

from canlayer.dbc import MessageSpec
from canlayer.e2e import COUNTER_MASK, E2E_OK, E2ERxState, e2e_check

REPO = Path(__file__).resolve().parents[2]
SPEC = etb_spec()
NAMES = sorted(m.name for m in SPEC if m.diag_role is None)  # COM; the UDS channel is ISO-TP


class Codec:
    """A message with the old codec's vocabulary, for the cantools comparisons below."""

    def __init__(self, m: MessageSpec) -> None:
        self.m = m
        self.message = m.message
        self.signal_names = m.signal_names
        self.length = m.length
        self.raw_ranges = tuple((f.lo_raw, f.hi_raw) for f in m.layout.fields)

    def encode_raw(self, values):  # type: ignore[no-untyped-def]
        return self.m.layout.pack(values)

    def decode_raw(self, data):  # type: ignore[no-untyped-def]
        return self.m.layout.unpack(data)


FRAMES = {name: Codec(SPEC[name]) for name in NAMES}


def _cantools_decode(codec: Codec, data: bytes) -> tuple[int, ...]:
    d = codec.message.decode(data, scaling=False, decode_choices=False)
    return tuple(d[n] for n in codec.signal_names)


def _values(codec: Codec, ranges: tuple[tuple[int, int], ...]) -> st.SearchStrategy:
    return st.tuples(*(st.integers(lo, hi) for lo, hi in ranges))


def _width_ranges(codec: Codec) -> tuple[tuple[int, int], ...]:
    out = []
    for s in codec.message.signals:
        if s.is_signed:
            out.append((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1))
        else:
            out.append((0, (1 << s.length) - 1))
    return tuple(out)


def test_every_message_is_on_the_bus_with_its_conventions() -> None:
    sensors = SPEC["ETB_SENSORS"]
    assert SPEC.by_id[0x100] is sensors
    assert sensors.signal_names == ("SensorsCrc", "SensorsCounter", "Tps1Raw", "Tps2Raw",
                                    "MotorCurrent")
    assert (sensors.cycle_ms, sensors.e2e.data_id) == (1, 0x20)  # type: ignore[union-attr]
    assert (sensors.crc_index, sensors.counter_index) == (0, 1)  # typed in the DBC
    assert (SPEC["ETB_DIAG"].cycle_ms, SPEC["ETB_DIAG"].e2e.data_id) == (100, 0x42)  # type: ignore[union-attr]
    assert [m.name for m in SPEC if m.tick_end] == ["ETB_ACTUATION", "BENCH_SYNC"]
    assert SPEC["BENCH_SYNC"].source == "bench.dbc"


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_encode_decode_match_cantools_in_dbc_range(name: str, data: st.DataObject) -> None:
    codec = FRAMES[name]
    values = data.draw(_values(codec, codec.raw_ranges))
    frame = codec.encode_raw(values)
    named = dict(zip(codec.signal_names, values, strict=True))
    expected = codec.message.encode(named, scaling=False)
    assert bytes(frame) == expected
    assert codec.decode_raw(frame) == values == _cantools_decode(codec, expected)


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_full_width_values_match_cantools(name: str, data: st.DataObject) -> None:
    """Beyond the DBC's [min|max] (cantools strict=False), e.g. a saturation bug's raw values."""
    codec = FRAMES[name]
    values = data.draw(_values(codec, _width_ranges(codec)))
    expected = codec.message.encode(
        dict(zip(codec.signal_names, values, strict=True)), scaling=False, strict=False
    )
    assert bytes(codec.encode_raw(values)) == expected
    assert codec.decode_raw(expected) == values


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_decode_arbitrary_bytes_matches_cantools(name: str, data: st.DataObject) -> None:
    codec = FRAMES[name]
    raw = data.draw(st.binary(min_size=codec.length, max_size=codec.length))
    assert codec.decode_raw(raw) == _cantools_decode(codec, raw)


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_protected_frames_pass_cantools_e2e_check(name: str, data: st.DataObject) -> None:
    m = SPEC[name]
    values = list(data.draw(_values(FRAMES[name], FRAMES[name].raw_ranges)))
    counter = data.draw(st.integers(0, COUNTER_MASK))
    frame = m.encode(values, counter)
    assert m.e2e is not None
    assert m.length >= 4  # cantools checks profile 5 from 4 bytes on (BENCH_SYNC has 4 now)
    assert check_profile5_crc(bytes(frame), m.e2e.data_id) is True
    assert e2e_check(E2ERxState(), frame, m.e2e) == E2E_OK
    decoded = m.layout.unpack(frame)
    assert decoded[m.counter_index] == counter
    for i, v in enumerate(values):
        if i not in (m.crc_index, m.counter_index):
            assert decoded[i] == v


def test_every_protected_message_has_the_profile5_header() -> None:
    for m in SPEC:
        if m.diag_role is not None:
            assert m.e2e is None and not m.layout.fields, m.name  # ISO-TP bytes, no COM
            continue
        assert m.e2e is not None, m.name
        crc, ctr = m.layout.fields[m.crc_index], m.layout.fields[m.counter_index]
        assert (crc.shift, crc.bits, ctr.shift, ctr.bits) == (0, 16, 16, 8), m.name
        assert 3 <= m.length <= 8


def test_encode_protected_ignores_crc_and_counter_slots() -> None:
    m = SPEC["ETB_ACTUATION"]
    a = m.encode((0, 0, 1, -16384), 7)
    b = m.encode((0xABCD, 0xF0, 1, -16384), 7)
    assert a == b
    assert a[2] == 7  # the counter owns byte 2
    assert (a[3], a[4], a[5]) == (0x01, 0x00, 0xC0)  # HBridgeEnable at bit 24, Duty at 32..47


def test_out_of_width_value_refused() -> None:
    codec = FRAMES["ETB_SENSORS"]
    with pytest.raises(ValueError, match="Tps1Raw"):
        codec.encode_raw((0, 0, 4096, 0, 0))
    with pytest.raises(ValueError, match="MotorCurrent"):
        codec.encode_raw((0, 0, 0, 0, -32769))
    with pytest.raises(ValueError, match="expected 5 values"):
        codec.encode_raw((0, 0, 0))
    with pytest.raises(ValueError):
        codec.decode_raw(b"\x00" * 7)
    with pytest.raises(ValueError):
        SPEC["ETB_SENSORS"].encode((0, 0, 0, 0, 0), COUNTER_MASK + 1)


def test_cantools_cli_decodes_our_frame() -> None:
    """`python -m cantools decode dbc/etb.dbc` on candump -L text gives the physical values."""
    codec = SPEC["ETB_SENSORS"]
    frame = codec.encode((0, 0, 1000, 3095, -512), 5)  # -512 Q10 = -0.5 A
    line = f"(0.001000) hil0 {codec.frame_id:03X}#{frame.hex().upper()}\n"
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "dbc/etb.dbc"],
        input=line,
        capture_output=True,
        text=True,
        cwd=REPO,
        check=True,
        timeout=60,
    ).stdout
    got = dict(re.findall(r"(\w+): (-?[\d.]+)", out))
    assert "ETB_SENSORS(" in out
    assert float(got["SensorsCounter"]) == 5
    assert float(got["Tps1Raw"]) == 1000
    assert float(got["Tps2Raw"]) == 3095
    assert float(got["MotorCurrent"]) == -0.5
    assert int(got["SensorsCrc"]) == frame[0] | frame[1] << 8  # little-endian
