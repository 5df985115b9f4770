"""The ECU's UDS server, tick by tick (``tests/udsbench.py``): sessions and S3, security access
and its lockout, the refusals with their negative response codes, the download into the
inactive bank, and the reset that boots what was flashed. Every refusal leaves the active
image active."""

from __future__ import annotations

import zlib
from pathlib import Path

import pytest
from ecubench import EcuBench
from udsbench import UdsTester, ecu_with_nvm, image_for

from canlayer.image import read_header
from firmware.common import uds_defs as d
from firmware.common.states import STATE_LIMP
from firmware.diag import BOOT_DTC_BIT

NEW_GAINS = {"pos_bandwidth_hz": 6.0}  # etb: the PID gains follow the bandwidth


def nrc(answer: bytes | None) -> int | None:
    assert answer is not None and answer[0] == 0x7F, answer
    return answer[2]


def flash(t: UdsTester, image: bytes) -> bytes | None:
    """The whole sequence up to the commit; returns the commit's answer."""
    t.unlock()
    assert t.erase() == b"\x71\x01\xff\x00\x00"
    answers = t.download(image)
    assert answers[0] == b"\x74\x20\x01\x02" and answers[-1] == b"\x77", answers
    crc = zlib.crc32(image).to_bytes(4, "big")
    assert t.ask(b"\x31\x01\x02\x02" + crc) == b"\x71\x01\x02\x02\x00"
    return t.ask(b"\x31\x01\xff\x01")


def did(t: UdsTester, ident: int) -> bytes:
    a = t.ask(b"\x22" + ident.to_bytes(2, "big"))
    assert a is not None and a[:3] == b"\x62" + ident.to_bytes(2, "big"), a
    return a[3:]


@pytest.fixture
def tester(tmp_path: Path) -> UdsTester:
    return UdsTester(ecu_with_nvm(tmp_path))


def test_a_fresh_ecu_boots_its_defaults_and_says_so(tester: UdsTester) -> None:
    assert did(tester, d.DID_ACTIVE_BANK) == b"\x00"
    assert did(tester, d.DID_SOFTWARE_VERSION) == b"0.0.0"
    assert did(tester, d.DID_BOOT_SOURCE).startswith(b"defaults: no valid image")
    assert did(tester, d.DID_BOOT_COUNT) == (1).to_bytes(4, "big")
    answer = tester.ask(b"\x19\x02\xff")
    assert answer[:3] == b"\x59\x02\x09"
    assert d.dtc_number(BOOT_DTC_BIT).to_bytes(3, "big") + b"\x09" in answer[3:]


def test_flash_then_reset_boots_the_new_image(tester: UdsTester) -> None:
    image = image_for("etb", NEW_GAINS, (1, 2, 3))
    assert flash(tester, image) == b"\x71\x01\xff\x01\x00"
    node = tester.node
    assert node.programming and node.app.ecu_state == STATE_LIMP
    assert node.app.duty_q15 == 0  # the actuator safe while programming
    assert tester.ask(b"\x11\x01") == b"\x51\x01"
    tester.tick(2)
    assert node.resets == 1 and not node.programming
    assert did(tester, d.DID_SOFTWARE_VERSION) == b"1.2.3"
    assert did(tester, d.DID_ACTIVE_BANK) == b"\x01"
    assert int.from_bytes(did(tester, d.DID_IMAGE_CRC), "big") == read_header(image).payload_crc
    assert did(tester, d.DID_BOOT_COUNT) == (2).to_bytes(4, "big")
    assert node.cal is not node.start_cal  # the calibration record the image's values built
    assert node.cal == node.definition.build_calibration(NEW_GAINS)
    # and the next download goes to the other bank
    assert flash(tester, image_for("etb", {}, (1, 2, 4))) == b"\x71\x01\xff\x01\x00"
    tester.ask(b"\x11\x01")
    tester.tick(2)
    assert did(tester, d.DID_ACTIVE_BANK) == b"\x02"


def test_the_sequence_is_enforced(tester: UdsTester) -> None:
    # programming only from extended; the flash services only in programming
    assert nrc(tester.ask(b"\x10\x02")) == 0x7E
    assert nrc(tester.ask(b"\x34\x00\x44" + bytes(8))) == 0x7F
    assert nrc(tester.ask(b"\x27\x01")) == 0x7F
    assert tester.ask(b"\x10\x03")[:2] == b"\x50\x03"
    assert tester.ask(b"\x10\x02")[:2] == b"\x50\x02"
    # locked: 0x33
    assert nrc(tester.ask(b"\x31\x01\xff\x00")) == 0x33
    assert nrc(tester.ask(b"\x34\x00\x44" + bytes(4) + (100).to_bytes(4, "big"))) == 0x33
    # a key without a seed: 0x24
    assert nrc(tester.ask(b"\x27\x02\x00\x00\x00\x00")) == 0x24


def test_protocol_refusals_leave_the_active_image_active(tester: UdsTester) -> None:
    """With an image active: each misuse gets its code, and the image boots again after."""
    assert flash(tester, image_for("etb", {}, (1, 0, 0))) == b"\x71\x01\xff\x01\x00"
    tester.ask(b"\x11\x01")
    tester.tick(2)
    image = image_for("etb", NEW_GAINS, (1, 1, 0))
    size = len(image).to_bytes(4, "big")
    tester.ask(b"\x10\x03")
    tester.ask(b"\x10\x02")
    assert nrc(tester.ask(b"\x31\x01\xff\x00")) == 0x33  # no security access
    assert nrc(tester.ask(b"\x34\x00\x44" + bytes(4) + size)) == 0x33
    seed = tester.ask(b"\x27\x01")
    assert nrc(tester.ask(b"\x27\x02" + bytes(x ^ 0xFF for x in seed[2:]))) == 0x35
    tester.security()
    assert nrc(tester.ask(b"\x37")) == 0x24  # transfer exit without a download
    assert tester.erase() == b"\x71\x01\xff\x00\x00"
    assert tester.ask(b"\x34\x00\x44" + bytes(4) + size)[0] == 0x74
    assert nrc(tester.ask(b"\x36\x02" + image[:256])) == 0x73  # the counter starts at 1
    assert tester.ask(b"\x36\x01" + image[:256]) == b"\x76\x01"
    assert nrc(tester.ask(b"\x36\x02" + image[256:] + bytes(4))) == 0x71  # too much data
    assert nrc(tester.ask(b"\x31\x01\xff\x01")) == 0x24  # no complete download to check
    assert tester.ask(b"\x11\x01") == b"\x51\x01"
    tester.tick(2)
    assert did(tester, d.DID_SOFTWARE_VERSION) == b"1.0.0"
    assert did(tester, d.DID_ACTIVE_BANK) == b"\x01"


def test_wrong_keys_lock_the_ecu_out(tester: UdsTester) -> None:
    tester.ask(b"\x10\x03")
    for i in range(d.SECURITY_ATTEMPTS):
        seed = tester.ask(b"\x27\x01")
        assert seed[:2] == b"\x67\x01" and seed[2:] != bytes(4)
        wrong = (int.from_bytes(seed[2:], "big") ^ 0x5A5A).to_bytes(4, "big")
        expected = 0x36 if i == d.SECURITY_ATTEMPTS - 1 else 0x35
        assert nrc(tester.ask(b"\x27\x02" + wrong)) == expected
    assert nrc(tester.ask(b"\x27\x01")) == 0x37  # the delay runs
    start = tester.ticks
    for _ in range(d.SECURITY_LOCKOUT_MS // 1000 - 1):
        tester.tick(1000)
        assert tester.ask(b"\x3e\x00") == b"\x7e\x00"  # the session kept alive (S3 5 s)
    assert tester.ticks - start < d.SECURITY_LOCKOUT_MS
    assert nrc(tester.ask(b"\x27\x01")) == 0x37
    tester.tick(d.SECURITY_LOCKOUT_MS - (tester.ticks - start))
    assert tester.ask(b"\x27\x01")[:2] == b"\x67\x01"  # over: a new seed
    seed = tester.ask(b"\x27\x01")
    wrong = (int.from_bytes(seed[2:], "big") ^ 1).to_bytes(4, "big")
    assert nrc(tester.ask(b"\x27\x02" + wrong)) == 0x36  # one more wrong key: the delay again
    assert nrc(tester.ask(b"\x27\x01")) == 0x37


def test_s3_drops_the_session(tester: UdsTester) -> None:
    tester.ask(b"\x10\x03")
    tester.tick(d.S3_MS - 10)
    assert tester.node.diag.server.session == d.SESSION_EXTENDED
    tester.tick(20)
    assert tester.node.diag.server.session == d.SESSION_DEFAULT
    assert tester.ask(b"\x3e\x80") is None  # suppressed positive answer
    assert tester.ask(b"\x3e\x00") == b"\x7e\x00"


def test_download_refusals(tester: UdsTester) -> None:
    image = image_for("etb", NEW_GAINS)
    tester.unlock()
    # no erase yet: not accepted
    assert nrc(tester.ask(b"\x34\x00\x44" + bytes(4) + len(image).to_bytes(4, "big"))) == 0x70
    # the erase takes ERASE_MS and says so with 0x78 at once
    assert tester.ask(b"\x31\x01\xff\x00", pending=True) == b"\x7f\x31\x78"
    assert nrc(tester.ask(b"\x3e\x00")) == 0x21  # busy
    tester.tick(d.ERASE_MS)
    assert tester.answers[-1] == b"\x71\x01\xff\x00\x00"
    assert nrc(tester.ask(b"\x37")) == 0x24  # exit without a download
    assert nrc(tester.ask(b"\x36\x01" + bytes(8))) == 0x24  # data without a download
    bad_address = b"\x34\x00\x44\x00\x00\x10\x00" + len(image).to_bytes(4, "big")
    assert nrc(tester.ask(bad_address)) == 0x31
    assert nrc(tester.ask(b"\x34\x00\x44" + bytes(4) + (1 << 20).to_bytes(4, "big"))) == 0x31
    assert tester.ask(b"\x34\x00\x44" + bytes(4) + len(image).to_bytes(4, "big"))[0] == 0x74
    assert tester.ask(b"\x36\x01" + image[:256]) == b"\x76\x01"
    assert tester.ask(b"\x36\x01" + image[:256]) == b"\x76\x01"  # a repeat: not written twice
    assert nrc(tester.ask(b"\x36\x03" + image[256:])) == 0x73  # wrong counter
    assert nrc(tester.ask(b"\x36\x02" + bytes(d.BLOCK_DATA_BYTES + 1))) == 0x13  # > MNBL
    too_much = image[256:] + bytes(8)
    assert nrc(tester.ask(b"\x36\x02" + too_much)) == 0x71
    assert nrc(tester.ask(b"\x37")) == 0x24  # not all data yet
    assert tester.ask(b"\x36\x02" + image[256:]) == b"\x76\x02"
    assert tester.ask(b"\x37") == b"\x77"
    # the dependency check verifies the whole image: 0x78 at once, the verdict a tick later
    assert tester.ask(b"\x31\x01\xff\x01", pending=True) == b"\x7f\x31\x78"
    tester.tick(1)
    assert tester.answers[-1] == b"\x71\x01\xff\x01\x00"


@pytest.mark.parametrize(("what", "make", "code", "reason"), [
    ("corrupted", lambda: _flip(image_for("etb", NEW_GAINS), 40), 0x72, b"CRC"),
    ("other ECU", lambda: image_for("winch", {}), 0x22, b"image for winch, this ECU is etb"),
    ("bad tag", lambda: image_for("etb", NEW_GAINS, key=bytes(range(32))), 0x72, b"tag"),
])
def test_a_bad_image_is_refused_and_the_old_one_stays(tester: UdsTester, what, make, code,
                                                      reason) -> None:  # type: ignore[no-untyped-def]
    good = image_for("etb", {}, (1, 0, 0))
    assert flash(tester, good) == b"\x71\x01\xff\x01\x00"
    tester.ask(b"\x11\x01")
    tester.tick(2)
    assert did(tester, d.DID_ACTIVE_BANK) == b"\x01"
    assert nrc(flash(tester, make())) == code
    err = did(tester, d.DID_PROGRAMMING_ERROR)
    assert err[0] == code and reason in err, err
    tester.ask(b"\x11\x01")
    tester.tick(2)
    assert did(tester, d.DID_ACTIVE_BANK) == b"\x01"  # the old image still boots
    assert did(tester, d.DID_SOFTWARE_VERSION) == b"1.0.0"


def test_no_downgrade_unless_allowed(tmp_path: Path) -> None:
    for allowed in (False, True):
        t = UdsTester(ecu_with_nvm(tmp_path / str(allowed), downgrades=allowed))
        assert flash(t, image_for("etb", {}, (2, 0, 0))) == b"\x71\x01\xff\x01\x00"
        t.ask(b"\x11\x01")
        t.tick(2)
        answer = flash(t, image_for("etb", {}, (1, 9, 9)))
        if allowed:
            assert answer == b"\x71\x01\xff\x01\x00"
        else:
            assert nrc(answer) == 0x22
            assert b"older than the active 2.0.0" in did(t, d.DID_PROGRAMMING_ERROR)


def test_dtcs_read_with_freeze_values_and_cleared(tester: UdsTester) -> None:
    bench = EcuBench(node=tester.node)
    bench.to_run()
    for _ in range(50):
        bench.step(sensors=False)  # the sensor frames stop: their timeout DTC
    app_dtcs = sorted(tester.node.app.dtc.records)
    assert app_dtcs, "expected the receive timeouts' DTCs"
    answer = tester.ask(b"\x19\x02\xff")
    listed = {int.from_bytes(answer[i:i + 3], "big") for i in range(3, len(answer), 4)}
    assert listed == {d.dtc_number(b) for b in app_dtcs} | {d.dtc_number(BOOT_DTC_BIT)}
    bit = app_dtcs[0]
    rec = tester.node.app.dtc.records[bit]
    snap = tester.ask(b"\x19\x04" + d.dtc_number(bit).to_bytes(3, "big") + b"\x01")
    assert snap[:6] == b"\x59\x04" + d.dtc_number(bit).to_bytes(3, "big") + b"\x09"
    assert snap[6:10] == b"\x01\x01" + d.DID_FREEZE_FRAME.to_bytes(2, "big")
    assert int.from_bytes(snap[10:14], "big") == rec.first_tick  # 1 ms ticks
    assert int.from_bytes(snap[14:18], "big", signed=True) == rec.freeze_value
    assert nrc(tester.ask(b"\x14\x12\x34\x56")) == 0x31
    # DTC setting off (extended session): cleared, the DTC of the fault still present is not
    # latched again until the setting is on again
    tester.ask(b"\x10\x03")
    assert tester.ask(b"\x85\x02") == b"\xc5\x02"
    assert tester.ask(b"\x14\xff\xff\xff") == b"\x54"
    for _ in range(50):
        bench.step(sensors=False)
    assert not tester.node.app.dtc.records
    assert tester.ask(b"\x85\x01") == b"\xc5\x01"
    for _ in range(50):
        bench.step(sensors=False)
    assert tester.node.app.dtc.records  # DTC setting on again: latched


def test_live_values_and_the_functional_address(tester: UdsTester) -> None:
    spec = tester.node.spec
    live = spec.live_signals("ETB_ECU")
    names = [(m.name, m.signal_names[i]) for m, i in live]
    i = names.index(("ETB_STATUS", "EcuState"))
    assert int.from_bytes(did(tester, d.DID_LIVE_BASE + i), "big") == tester.node.app.ecu_state
    assert nrc(tester.ask(b"\x22" + (d.DID_LIVE_BASE + len(live)).to_bytes(2, "big"))) == 0x31
    # functional: a TesterPresent is answered, an unsupported service is not (ISO 14229-1 7.5)
    assert tester.ask(b"\x3e\x00", functional=True) == b"\x7e\x00"
    assert tester.ask(b"\xba\x00", functional=True) is None
    assert nrc(tester.ask(b"\xba\x00")) == 0x11


def test_comm_control_keeps_only_the_tick_end_frame(tester: UdsTester) -> None:
    tester.ask(b"\x10\x03")
    assert tester.ask(b"\x28\x03\x01") == b"\x68\x03"
    sent = set()
    for _ in range(20):
        sent |= {m.arbitration_id for m in tester.node.tick()}
    assert sent == {tester.node.spec["ETB_ACTUATION"].frame_id}
    tester.ask(b"\x10\x01")  # back to default: normal messages again
    sent = set()
    for _ in range(20):
        sent |= {m.arbitration_id for m in tester.node.tick()}
    assert tester.node.spec["ETB_STATUS"].frame_id in sent


def test_the_winch_has_the_same_server(tmp_path: Path) -> None:
    t = UdsTester(ecu_with_nvm(tmp_path, "winch"))
    assert (t.req_id, t.resp_id) == (0x7E1, 0x7E9)
    image = image_for("winch", {"pid_kp_v_per_rev": 6.0}, (1, 0, 0))
    assert flash(t, image) == b"\x71\x01\xff\x01\x00"
    t.ask(b"\x11\x01")
    t.tick(2)
    assert t.node.cal == t.node.definition.build_calibration({"pid_kp_v_per_rev": 6.0})


def _flip(blob: bytes, at: int) -> bytes:
    b = bytearray(blob)
    b[at] ^= 0x01
    return bytes(b)



def test_the_boot_dtc_is_no_application_dtc() -> None:
    from hil.targets import registry

    for target in registry().values():
        assert max(target.ecu.dtc_info) < BOOT_DTC_BIT, target.name


def test_a_failing_port_is_a_general_reject_not_a_crash(tester: UdsTester) -> None:
    def broken(did: int) -> bytes:
        raise OSError("the NVM's disk is gone")

    tester.node.diag.server.port.read_did = broken
    assert nrc(tester.ask(b"\x22\xf1\x89")) == 0x10
    assert tester.node.diag.server.port_errors == 1
    assert tester.ask(b"\x3e\x00") == b"\x7e\x00"  # and the server goes on
