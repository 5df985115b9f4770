"""hil.frames: the fast raw codec must agree bit for bit with cantools on every DBC message."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
from cantools.autosar.end_to_end import check_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from firmware.common.e2e import E2E_OK, E2ERxState, e2e_check
from hil.frames import DBC_DIR_ENV, DbcError, EtbFrames, FrameCodec, dbc_path, load_dbc

REPO = Path(__file__).resolve().parents[1]
FRAMES = EtbFrames()
NAMES = sorted(FRAMES.by_name)


def _cantools_decode(codec: FrameCodec, data: bytes) -> tuple[int, ...]:
    d = codec.message.decode(data, scaling=False, decode_choices=False)
    return tuple(d[n] for n in codec.signal_names)


def _values(codec: FrameCodec, ranges: tuple[tuple[int, int], ...]) -> st.SearchStrategy:
    return st.tuples(*(st.integers(lo, hi) for lo, hi in ranges))


def _width_ranges(codec: FrameCodec) -> tuple[tuple[int, int], ...]:
    out = []
    for s in codec.message.signals:
        if s.is_signed:
            out.append((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1))
        else:
            out.append((0, (1 << s.length) - 1))
    return tuple(out)


def test_every_message_has_a_codec() -> None:
    db = load_dbc()
    assert sorted(m.name for m in db.messages) == NAMES
    assert set(FRAMES.by_id) == {m.frame_id for m in db.messages}
    assert FRAMES.ETB_SENSORS is FRAMES.by_id[0x100]
    assert FRAMES.ETB_SENSORS.signal_names == (
        "SensorsCrc",
        "SensorsCounter",
        "Tps1Raw",
        "Tps2Raw",
        "MotorCurrent",
    )
    assert (FRAMES.ETB_SENSORS.cycle_time_ms, FRAMES.ETB_SENSORS.data_id) == (1, 0x20)
    assert (FRAMES.ETB_DIAG.cycle_time_ms, FRAMES.ETB_DIAG.data_id) == (100, 0x42)
    assert len(FRAMES) == len(NAMES)


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_encode_decode_match_cantools_in_dbc_range(name: str, data: st.DataObject) -> None:
    codec = FRAMES.by_name[name]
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
    codec = FRAMES.by_name[name]
    values = data.draw(_values(codec, _width_ranges(codec)))
    expected = codec.message.encode(
        dict(zip(codec.signal_names, values, strict=True)), scaling=False, strict=False
    )
    assert bytes(codec.encode_raw(values)) == expected
    assert codec.decode_raw(expected) == values


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_decode_arbitrary_bytes_matches_cantools(name: str, data: st.DataObject) -> None:
    codec = FRAMES.by_name[name]
    raw = data.draw(st.binary(min_size=codec.length, max_size=codec.length))
    assert codec.decode_raw(raw) == _cantools_decode(codec, raw)


@pytest.mark.parametrize("name", NAMES)
@given(data=st.data())
def test_protected_frames_pass_cantools_e2e_check(name: str, data: st.DataObject) -> None:
    codec = FRAMES.by_name[name]
    values = list(data.draw(_values(codec, codec.raw_ranges)))
    counter = data.draw(st.integers(0, 15))
    frame = codec.encode_protected(values, counter)
    assert check_profile2_crc(bytes(frame), codec.data_id)
    assert e2e_check(E2ERxState(), frame, codec.data_id) == E2E_OK
    decoded = codec.decode_raw(frame)
    assert decoded[codec.counter_index] == counter
    for i, v in enumerate(values):
        if i not in (codec.crc_index, codec.counter_index):
            assert decoded[i] == v


def test_encode_protected_ignores_crc_and_counter_slots() -> None:
    codec = FRAMES.ETB_ACTUATION
    a = codec.encode_protected((0, 0, 1, -16384), 7)
    b = codec.encode_protected((0xAB, 0xF, 1, -16384), 7)
    assert a == b
    assert a[1] == 0x17  # HBridgeEnable in bit 12, counter in the low nibble


def test_out_of_width_value_refused() -> None:
    codec = FRAMES.ETB_SENSORS
    with pytest.raises(ValueError, match="Tps1Raw"):
        codec.encode_raw((0, 0, 4096, 0, 0))
    with pytest.raises(ValueError, match="MotorCurrent"):
        codec.encode_raw((0, 0, 0, 0, -32769))
    with pytest.raises(ValueError, match="expected 5 values"):
        codec.encode_raw((0, 0, 0))
    with pytest.raises(ValueError):
        codec.decode_raw(b"\x00" * 6)
    with pytest.raises(ValueError):
        codec.encode_protected((0, 0, 0, 0, 0), 16)


def test_missing_dbc_raises_dbc_error(tmp_path: Path) -> None:
    missing = tmp_path / "nope.dbc"
    with pytest.raises(DbcError, match="DBC file not found: .*nope.dbc"):
        load_dbc(missing)


def test_unparsable_dbc_raises_dbc_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 1 X: 8 A\n SG_ S : 0|8@1+ (1,0) [0|{{{ "" B\n')
    with pytest.raises(DbcError, match="cannot parse DBC") as info:
        load_dbc(bad)
    assert "\n" not in str(info.value)


def test_env_overrides_dbc_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copy(REPO / "dbc" / "etb.dbc", tmp_path / "etb.dbc")
    monkeypatch.setenv(DBC_DIR_ENV, str(tmp_path))
    assert dbc_path() == tmp_path / "etb.dbc"
    assert len(load_dbc().messages) == len(NAMES)
    monkeypatch.setenv(DBC_DIR_ENV, str(tmp_path / "empty"))
    with pytest.raises(DbcError, match=DBC_DIR_ENV):
        load_dbc()


_UNSUPPORTED = {
    "big-endian": 'BO_ 1 BE: 8 A\n SG_ S : 7|16@0+ (1,0) [0|0] "" B\n',
    "multiplexed": (
        'BO_ 2 MUX: 8 A\n SG_ M M : 0|8@1+ (1,0) [0|0] "" B\n'
        ' SG_ S0 m0 : 8|8@1+ (1,0) [0|0] "" B\n SG_ S1 m1 : 8|8@1+ (1,0) [0|0] "" B\n'
    ),
}


@pytest.mark.parametrize("kind", sorted(_UNSUPPORTED))
def test_unsupported_messages_refused(kind: str) -> None:
    text = 'VERSION ""\nNS_ :\nBS_:\nBU_: A B\n' + _UNSUPPORTED[kind]
    db = cantools.database.load_string(text, database_format="dbc")
    with pytest.raises(DbcError, match=kind):
        FrameCodec(db.messages[0])


def test_cantools_cli_decodes_our_frame() -> None:
    """`python -m cantools decode dbc/etb.dbc` on candump -L text gives the physical values."""
    codec = FRAMES.ETB_SENSORS
    frame = codec.encode_protected((0, 0, 1000, 3095, -512), 5)  # -512 Q10 = -0.5 A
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
    assert int(got["SensorsCrc"]) == frame[0]
