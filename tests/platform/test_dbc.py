"""canlayer.dbc: the conventions the bench reads from a DBC, each refused with one clear line."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from ecubench import etb_spec

from canlayer.dbc import DBC_DIR_ENV, DBC_MAX_BYTES, BusSpec, DbcError, dbc_path, load_database

REPO = Path(__file__).resolve().parents[2]
HEAD = '''VERSION ""
NS_ :
BS_:
BU_: A B
'''
DEFS = '''BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_ BO_ "E2E_DataId" INT 0 65535;
BA_DEF_ BO_ "HilTickEnd" INT 0 1;
BA_DEF_ SG_ "E2E_Role" ENUM "None","Crc","Counter";
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_DEF_DEF_ "E2E_DataId" 0;
BA_DEF_DEF_ "HilTickEnd" 0;
BA_DEF_DEF_ "E2E_Role" "None";
'''


def protected(fid: int, name: str, data_id: int, cycle: int = 1, tick_end: int = 0,
              crc: str = "0|16", ctr: str = "16|8") -> tuple[str, str]:
    """One E2E-protected message: the profile-5 header (CRC 0|16, counter 16|8) and a value."""
    body = (f'BO_ {fid} {name}: 5 A\n SG_ {name}Crc : {crc}@1+ (1,0) [0|65535] "" B\n'
            f' SG_ {name}Ctr : {ctr}@1+ (1,0) [0|255] "" B\n'
            f' SG_ {name}Val : 24|16@1+ (0.00390625,0) [0|100] "" B\n\n')
    attrs = (f'BA_ "GenMsgCycleTime" BO_ {fid} {cycle};\nBA_ "E2E_DataId" BO_ {fid} {data_id};\n'
             f'BA_ "HilTickEnd" BO_ {fid} {tick_end};\n'
             f'BA_ "E2E_Role" SG_ {fid} {name}Crc 1;\nBA_ "E2E_Role" SG_ {fid} {name}Ctr 2;\n')
    return body, attrs


def write(tmp_path: Path, name: str, *messages: tuple[str, str], extra: str = "") -> Path:
    p = tmp_path / name
    p.write_text(HEAD + "".join(b for b, _ in messages) + DEFS + "".join(a for _, a in messages)
                 + extra)
    return p


def test_the_shipped_dbcs_follow_the_conventions() -> None:
    spec = etb_spec()
    assert len(spec) == 12 and set(spec.nodes) >= {"ETB_ECU", "ETB_PLANT", "VEHICLE", "BENCH",
                                                   "TESTER"}
    com = [m for m in spec if m.diag_role is None]
    assert len(com) == 9 and all(m.e2e is not None and m.cycle_ticks for m in com)
    # the UDS channel: ISO-TP frames, event-driven, unprotected, and no COM message
    assert spec.diag_ids("ETB_ECU") == (0x7E0, 0x7E8, 0x7DF)
    diag = [m for m in spec if m.diag_role is not None]
    assert all(m.e2e is None and m.cycle_ticks is None and m.length == 8 for m in diag)
    assert not {m.name for m in diag} & {m.name for m in spec.sent_by(["ETB_ECU", "TESTER"])
                                         + spec.received_by(["ETB_ECU", "TESTER"])}


def test_a_diag_message_must_look_like_iso_tp(tmp_path: Path) -> None:
    p = write(tmp_path, "a.dbc", protected(0x100, "M1", 1),
              extra='BA_DEF_ BO_ "DiagRole" ENUM "None","PhysReq","PhysResp","FuncReq";\n'
                    'BA_ "DiagRole" BO_ 256 1;\n')
    with pytest.raises(DbcError, match="M1: a DiagRole message carries ISO-TP frames"):
        BusSpec([p])


def test_a_good_two_file_bus(tmp_path: Path) -> None:
    a = write(tmp_path, "a.dbc", protected(0x100, "M1", 1), protected(0x101, "M2", 2, 10))
    b = write(tmp_path, "b.dbc", protected(0x10, "SYNC", 3, tick_end=1))
    spec = BusSpec([a, b])
    assert [m.name for m in spec.tx_order(["A"])] == ["M1", "M2", "SYNC"]
    assert spec["M2"].cycle_ticks == 10 and spec["SYNC"].tick_end
    assert [m.name for m in spec.received_by(["B"])] == ["M1", "M2", "SYNC"]


@pytest.mark.parametrize(("files", "needle"), [
    ((("a.dbc", [(0x100, "M1", 1)]), ("b.dbc", [(0x100, "M2", 2)])), "message id 0x100 twice"),
    ((("a.dbc", [(0x100, "M1", 1)]), ("b.dbc", [(0x101, "M1", 2)])), "message name M1 twice"),
    ((("a.dbc", [(0x100, "M1", 7), (0x101, "M2", 7)]),), "E2E data id 7 twice"),
])
def test_clashes_across_the_bus_are_refused(tmp_path: Path, files, needle: str) -> None:  # type: ignore[no-untyped-def]
    paths = [write(tmp_path, name, *(protected(*m) for m in msgs)) for name, msgs in files]
    with pytest.raises(DbcError, match=needle):
        BusSpec(paths)


@pytest.mark.parametrize(("kw", "needle"), [
    ({"crc": "0|8", "ctr": "8|4"}, "E2E layout .* use E2E profile 5's header"),  # profile 2's
    ({"crc": "0|8", "ctr": "12|4"}, "E2E layout"),
    ({"crc": "0|16", "ctr": "16|4"}, "E2E layout"),
    ({"crc": "8|16", "ctr": "0|8"}, "E2E layout"),
    ({"tick_end": 1, "extra": "two"}, "more than one HilTickEnd"),
])
def test_unsupported_e2e_layouts_and_two_tick_ends(tmp_path: Path, kw: dict, needle: str) -> None:
    extra = kw.pop("extra", None)
    msgs = [protected(0x100, "M1", 1, **kw)]
    if extra:
        msgs.append(protected(0x101, "M2", 2, tick_end=1))
    with pytest.raises(DbcError, match=needle):
        BusSpec([write(tmp_path, "a.dbc", *msgs)])


def test_data_ids_are_16_bit(tmp_path: Path) -> None:
    spec = BusSpec([write(tmp_path, "a.dbc", protected(0x100, "M1", 0x1234))])
    assert spec["M1"].e2e.data_id == 0x1234  # type: ignore[union-attr]
    wide = write(tmp_path, "b.dbc", protected(0x100, "M1", 70000))
    wide.write_text(wide.read_text().replace("INT 0 65535", "INT 0 100000"))
    with pytest.raises(DbcError, match="E2E_DataId 70000 does not fit 16 bits"):
        BusSpec([wide])


def test_data_id_without_typed_fields_and_typed_fields_without_data_id(tmp_path: Path) -> None:
    body, attrs = protected(0x100, "M1", 1)
    untyped = attrs.replace('BA_ "E2E_Role" SG_ 256 M1Ctr 2;\n', "")
    with pytest.raises(DbcError, match="no signals typed E2E_Role"):
        BusSpec([write(tmp_path, "a.dbc", (body, untyped))])
    no_id = attrs.replace('BA_ "E2E_DataId" BO_ 256 1;\n', "")
    with pytest.raises(DbcError, match="but no E2E_DataId"):
        BusSpec([write(tmp_path, "b.dbc", (body, no_id))])


def test_cycle_times_scales_and_formats(tmp_path: Path) -> None:
    body, attrs = protected(0x100, "M1", 1)
    with pytest.raises(DbcError, match="power-of-two"):
        BusSpec([write(tmp_path, "a.dbc", (body.replace("0.00390625", "0.1"), attrs))])
    with pytest.raises(DbcError, match="29-bit"):
        BusSpec([write(tmp_path, "b.dbc", (body.replace("BO_ 256", "BO_ 2147483904"),
                                            attrs.replace(" 256 ", " 2147483904 ")))])
    with pytest.raises(DbcError, match="big-endian"):
        BusSpec([write(tmp_path, "c.dbc", (body.replace("24|16@1+", "31|16@0+"), attrs))])


def test_missing_unparsable_oversized_and_non_regular_files(tmp_path: Path) -> None:
    with pytest.raises(DbcError, match="DBC file not found: .*nope.dbc"):
        load_database(tmp_path / "nope.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 1 X: 8 A\n SG_ S : 0|8@1+ (1,0) [0|{{{ "" B\n')
    with pytest.raises(DbcError, match="cannot parse DBC") as info:
        load_database(bad)
    assert "\n" not in str(info.value)
    big = tmp_path / "big.dbc"
    big.write_text(" " * (DBC_MAX_BYTES + 1))
    with pytest.raises(DbcError, match="bytes, more than"):
        load_database(big)
    with pytest.raises(DbcError, match="not a regular file"):
        load_database(tmp_path)
    fifo = tmp_path / "fifo.dbc"
    os.mkfifo(fifo)
    with pytest.raises(DbcError, match="not a regular file"):
        load_database(fifo)  # would block forever if it were opened


def test_env_overrides_dbc_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copy(REPO / "dbc" / "etb.dbc", tmp_path / "etb.dbc")
    monkeypatch.setenv(DBC_DIR_ENV, str(tmp_path))
    assert dbc_path("etb.dbc") == tmp_path / "etb.dbc"
    assert len(BusSpec([dbc_path("etb.dbc")])) == 10  # 8 COM messages, UDS request, response
    monkeypatch.setenv(DBC_DIR_ENV, str(tmp_path / "empty"))
    with pytest.raises(DbcError, match=DBC_DIR_ENV):
        BusSpec([dbc_path("etb.dbc")])


def test_merged_dbc_holds_the_whole_bus(tmp_path: Path) -> None:
    spec = etb_spec()
    p = tmp_path / "bus.dbc"
    p.write_text(spec.merged_dbc_text())
    merged = BusSpec([p])
    assert [(m.name, m.frame_id, m.senders, m.cycle_ms, m.tick_end) for m in merged] == [
        (m.name, m.frame_id, m.senders, m.cycle_ms, m.tick_end) for m in spec]
    assert set(merged.nodes) == set(spec.nodes)
