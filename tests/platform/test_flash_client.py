"""The UDS client of ``hil flash`` and ``hil diag`` without the ECU's server: the decoding helpers
on literal bytes, bad input through the command line (one line, exit 2, before any frame), an
ECU that does not answer on a real unixcan channel (one line naming the step, exit 1, within a
few seconds), and the whole programming sequence against a scripted stand-in for the server on
python-can's virtual bus: the request bytes in order, 0xCC padding, the 0x78 wait, the block
counter's wrap, a lost answer repeated with the same counter, and each refusal's error line.

The stand-in (:class:`FakeEcu`) is this file's reading of REFERENCE section 8 and
``uds_defs``; it checks the client, not the server (``firmware/common/uds.py`` has its own)."""

from __future__ import annotations

import io
import itertools
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import can
import isotp
import pytest

from canlayer.image import build_image, load_key, read_header
from firmware.common import uds_defs as uds
from firmware.common.seedkey import key_for_seed, secret_words
from hil import cli
from hil.errors import RunError
from hil.targets import get_target
from hil.tester.diag import (
    DtcReport,
    FreezeFrame,
    UdsFailed,
    client_config,
    connect,
    decode_ascii,
    decode_freeze_frame,
    decode_i32,
    decode_programming_error,
    dtc_code,
    dtc_status_text,
    format_dtc,
    live_dids,
    nrc_text,
    programming_error_text,
    read_did,
    read_dids,
    read_dtcs,
    resolve_dids,
)
from hil.tester.flash import ProgressBar, flash
from tests.clihelp import REPO, env, error_lines

ETB = get_target("etb")
DEV_KEY = REPO / "keys" / "dev.key"
SECRET = secret_words(load_key(DEV_KEY), "etb")
REQ_ID, RESP_ID, _FUNC_ID = ETB.bus_spec().diag_ids(ETB.ecu.node)


def _image(tmp_path: Path, target: str = "etb", version: tuple[int, int, int] = (1, 2, 3)
           ) -> Path:
    blob = build_image(get_target(target).ecu.params, target, {}, version, load_key(DEV_KEY))
    path = tmp_path / f"{target}-{'.'.join(map(str, version))}.img"
    path.write_bytes(blob)
    return path


# --------------------------------------------------------------------------- pure decoding
def test_negative_response_codes_are_named_as_iso_14229_names_them():
    assert nrc_text(0x35) == "0x35 invalidKey"
    assert nrc_text(0x72) == "0x72 generalProgrammingFailure"
    assert nrc_text(0x73) == "0x73 wrongBlockSequenceCounter"
    assert nrc_text(0x78) == "0x78 requestCorrectlyReceived-ResponsePending"
    assert nrc_text(0xEE) == "0xEE unknown"


def test_did_payloads_decode_from_literal_bytes():
    assert decode_ascii(b"1.2.3") == "1.2.3"
    assert decode_ascii(b"1.\xff") == "1.\\xff"  # shown, never an exception
    assert decode_i32(b"\xff\xff\xff\xfe") == -2
    assert decode_freeze_frame(b"\x00\x00\x04\xd2\xff\xff\xff\xf6") == FreezeFrame(1234, -10)
    assert decode_programming_error(b"\x72bad tag") == (0x72, "bad tag")
    assert programming_error_text((0x72, "bad tag")) == "0x72 generalProgrammingFailure: bad tag"
    assert programming_error_text(decode_programming_error(b"")) == "none"
    with pytest.raises(ValueError):
        decode_freeze_frame(b"\x00" * 7)


def test_live_values_are_scaled_with_the_dbc_signal():
    live = {d.name: d for d in live_dids(ETB)}
    pos = live["ETB_STATUS.PositionPct"]
    assert pos.show(decode_i32((42 * 256 + 128).to_bytes(4, "big"))) == "42.5 %"
    assert live["ETB_STATUS.EcuState"].show(1) == "1 (RUN)"
    assert live["ETB_DIAG.DtcMask"].show(9) == "9"
    numbers = [d.number for d in live_dids(ETB)]
    assert numbers == list(range(uds.DID_LIVE_BASE, uds.DID_LIVE_BASE + len(numbers)))


def test_did_arguments_resolve_to_names_numbers_and_live_signals():
    names = [d.name for d in resolve_dids(["version", "0xFD01", "61833", "etb_status.positionpct",
                                           "0x1234"], ETB)]
    assert names == ["version", "crc", "version", "ETB_STATUS.PositionPct", "0x1234"]
    assert len(resolve_dids(["live"], ETB)) == len(ETB.bus_spec().live_signals(ETB.ecu.node))
    for bad in ("nope", "0x10000", "-1", ""):
        with pytest.raises(RunError, match="unknown DID"):
            resolve_dids([bad], ETB)


def test_dtcs_are_numbered_and_named_from_the_target():
    bit = next(iter(ETB.ecu.dtc_info))
    name, reason, unit = ETB.ecu.dtc_info[bit]
    number = uds.dtc_number(bit)
    assert dtc_code(number) == f"P10{bit:02X}-00"
    assert dtc_status_text(0x09) == "0x09 testFailed confirmedDTC"
    head, why = format_dtc(DtcReport(number, 0x09, FreezeFrame(1234, 7)), ETB.ecu.dtc_info)
    assert head.startswith(f"P10{bit:02X}-00  {name}  status 0x09") and "first at 1234 ms" in head
    assert why.strip() == reason
    assert "(no snapshot)" in format_dtc(DtcReport(number, 1), ETB.ecu.dtc_info)[0]
    assert format_dtc(DtcReport(0x123456, 1), ETB.ecu.dtc_info)[0].split()[1] == "unknown"


def test_the_freeze_frame_codec_reads_a_literal_snapshot_response():
    """0x59 04 as ISO 14229-1 frames it, decoded by udsoncan with our codec configuration."""
    from udsoncan import Response
    from udsoncan.services import ReadDTCInformation

    number = uds.dtc_number(3)
    payload = (bytes([0x59, 0x04]) + number.to_bytes(3, "big") + bytes([0x09, 0x01, 0x01])
               + uds.DID_FREEZE_FRAME.to_bytes(2, "big") + struct.pack(">Ii", 250, -3))
    cfg = client_config(ETB, 1.0)
    sub = ReadDTCInformation.Subfunction.reportDTCSnapshotRecordByDTCNumber
    r = ReadDTCInformation.interpret_response(
        Response.from_payload(payload), sub,
        didconfig=cfg["data_identifiers"], dtc_snapshot_did_size=cfg["dtc_snapshot_did_size"])
    snap = r.service_data.dtcs[0].snapshots[0]
    assert (r.service_data.dtcs[0].id, snap.did, snap.data) == (
        number, uds.DID_FREEZE_FRAME, FreezeFrame(250, -3))


def test_the_progress_bar_prints_a_line_a_second_and_the_last():
    out = io.StringIO()
    bar = ProgressBar(out)
    for i in range(0, 11):
        bar(i, 10, i * 256, 2560)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("  download [......") and " 0/10 blocks, 0/2560 bytes" in lines[0]
    assert lines[-1].startswith("  download [######")
    assert "10/10 blocks, 2560/2560 bytes" in lines[-1]
    assert len(lines) == 2  # well within a second


# --------------------------------------------------------------------------- bad input
def _cli(*args: str, env_: dict | None = None, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, env=env_)


BAD_INPUT = {
    "unknown target": (["flash", "--target", "nope", "--image", "{etb}"], "unknown target 'nope'"),
    "missing image": (["flash", "--target", "etb", "--image", "{d}/no.img"],
                      "no such image file"),
    "not an image": (["flash", "--target", "etb", "--image", str(DEV_KEY)], "not an image"),
    "other target": (["flash", "--target", "etb", "--image", "{winch}"],
                     "an image for winch, not for etb"),
    "bad key file": (["flash", "--target", "etb", "--image", "{etb}", "--key", "{etb}"],
                     "--key"),
    "missing key file": (["flash", "--target", "etb", "--image", "{etb}", "--key", "{d}/k"],
                         "no such key file"),
    "no channel": (["flash", "--target", "etb", "--image", "{etb}", "--transport", "unix"],
                   "needs --channel"),
    "bad timeout": (["flash", "--target", "etb", "--image", "{etb}", "--timeout-s", "0"],
                    "bad --timeout-s"),
    "missing --image": (["flash", "--target", "etb"], "--image"),
    "p2 zero": (["flash", "--target", "etb", "--image", "{etb}", "--p2-ms", "0"],
                "bad --p2-ms 0"),
    "p2 beyond p2 star": (["diag", "--target", "etb", "--transport", "unix", "--channel", "x",
                           "--p2-ms", "6000", "read", "version"], "bad --p2-ms 6000"),
    "diag unknown DID": (["diag", "--target", "etb", "--transport", "unix", "--channel", "x",
                          "read", "nope"], "unknown DID 'nope'"),
    "diag unknown target": (["diag", "--target", "nope", "read-dtc"], "unknown target"),
    "diag no command": (["diag", "--target", "etb"], "required"),
}


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("images")
    return {"etb": str(_image(d)), "winch": str(_image(d, "winch")), "d": str(d)}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_is_one_line_before_any_frame(images, case, capsys):
    """In-process (``hil.cli._main``, what ``hil`` runs after its imports): the subprocess tests
    below cover the process around it."""
    args, needle = BAD_INPUT[case]
    try:
        status = cli._main([a.format(**images) for a in args])
    except SystemExit as exc:  # argparse's errors
        status = exc.code
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err
    assert status == 2 and out == ""


# --------------------------------------------------------------------------- no answer
@pytest.fixture
def silent_member(tmp_path) -> Iterator[tuple[str, dict, list[can.Message]]]:
    """A unixcan channel whose only member reads every frame and answers none (in the test's
    own HIL_CAN_DIR, which conftest sets and ``env`` passes on)."""
    seen: list[can.Message] = []
    bus = can.Bus(interface="unixcan", channel="silent")
    notifier = can.Notifier(bus, [seen.append], timeout=0.1)
    try:
        yield "silent", env(tmp_path), seen
    finally:
        notifier.stop()
        bus.shutdown()


def test_an_ecu_that_does_not_answer_is_one_line_naming_the_step(silent_member, tmp_path):
    channel, e, seen = silent_member
    t0 = time.monotonic()
    r = _cli("flash", "--target", "etb", "--image", str(_image(tmp_path)), "--transport", "unix",
             "--channel", channel, env_=e)
    assert time.monotonic() - t0 < 10
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert error_lines(r.stderr) == [
        'error: hil flash: step "read boot count (22 FD03)": no response within 75 ms '
        '(P2 50 ms + 25 ms for the bus)'], r.stderr
    frames = [(m.arbitration_id, bytes(m.data)) for m in seen]
    assert frames == [(REQ_ID, bytes.fromhex("03 22 FD 03 CC CC CC CC"))]
    assert len(list(Path(e["HIL_CAN_DIR"]).glob("**/*.sock"))) == 1  # the silent member's only
    r = _cli("diag", "--target", "etb", "--transport", "unix", "--channel", channel, "read-dtc",
             env_=e)
    assert r.returncode == 1
    assert error_lines(r.stderr) == ['error: hil diag: step "read DTCs (19 02 09)": no response '
                                     'within 75 ms (P2 50 ms + 25 ms for the bus)'], r.stderr


def test_a_channel_with_nobody_on_it_is_refused_at_once(tmp_path):
    e = env(tmp_path)
    r = _cli("flash", "--target", "etb", "--image", str(_image(tmp_path)), "--transport", "unix",
             "--channel", "nobody", env_=e)
    assert r.returncode == 1
    assert error_lines(r.stderr) == [
        "error: hil flash: step \"open the bus\": unixcan channel 'nobody' has no member: no ECU "
        "runs there (`hil run etb --transport unix --channel nobody`)"]
    assert not list(Path(e["HIL_CAN_DIR"]).glob("**/*.sock"))


# --------------------------------------------------------------------------- a stand-in server
LATE_S = 0.1  # a late answer: after the client's P2 (75 ms), within two of them
LATE_REPEAT_S = 0.03  # and the repeat's answer, later than the client's next request


class FakeEcu:
    """Enough of the ECU's UDS server, on ISO-TP on a virtual bus, to drive the client through
    every step: sessions, seed and key, erase with a 0x78 first, download, the two checks, a
    reset that is silent for ``reboot_s`` and then reports the downloaded image."""

    SEED = 0x1234_5678

    def __init__(self, channel: str, *, mnbl: int = uds.MAX_BLOCK_LENGTH,
                 lose_answers: frozenset[int] = frozenset(), mute_counter: int | None = None,
                 late_answers: frozenset[int] = frozenset(),
                 refuse_key: bool = False,
                 refuse_dependencies: str | None = None, boot_old: bool = False,
                 erase_s: float = 0.15, reboot_s: float = 0.3) -> None:
        self.channel, self.mnbl, self.refuse_key = channel, mnbl, refuse_key
        self.lose, self.mute_counter = set(lose_answers), mute_counter
        self.late = set(late_answers)  # blocks answered after the client's P2 (a slow ECU)
        self.slow_repeat = False
        self.refuse_dependencies, self.boot_old = refuse_dependencies, boot_old
        self.erase_s, self.reboot_s = erase_s, reboot_s
        self.requests: list[bytes] = []
        self.frames: list[can.Message] = []
        self.session, self.version, self.crc, self.bank, self.boots = 1, "1.0.0", 0x1111, 1, 7
        self.buffer, self.last_block, self.writes, self.down_until = bytearray(), 0, 0, 0.0
        self.prog_error, self.dtcs = (0, ""), {3: (0x09, 1234, 7)}
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.notifier = can.Notifier(self.bus, [self._frame], timeout=0.05)
        self.stack = isotp.NotifierBasedCanStack(
            self.bus, self.notifier,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=RESP_ID, rxid=REQ_ID),
            params={"tx_padding": 0xCC, "tx_data_min_length": 8})
        self.stack.start()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.stack.stop()
        self.notifier.stop()
        self.bus.shutdown()

    def _frame(self, m: can.Message) -> None:
        if m.arbitration_id == REQ_ID:
            self.frames.append(m)

    def _serve(self) -> None:
        while not self.stop.is_set():
            req = self.stack.recv(block=True, timeout=0.05)
            if req is None or time.monotonic() < self.down_until:
                continue
            self.requests.append(bytes(req))
            for resp in self.handle(bytes(req)):
                if isinstance(resp, float):
                    time.sleep(resp)
                else:
                    self.stack.send(resp)

    def handle(self, r: bytes) -> list:
        sid = r[0]
        ok = bytes([sid + 0x40])

        def no(nrc: int) -> list:
            return [bytes([0x7F, sid, nrc])]

        if sid == 0x10:  # P2 50 ms, P2* 5000 ms in 10 ms units (ISO 14229-1:2013)
            self.session = r[1]
            return [ok + r[1:2] + struct.pack(">HH", uds.P2_MS, uds.P2_STAR_MS // 10)]
        if sid in (0x85, 0x28):
            return [ok + r[1:2]]
        if sid == 0x27:
            if self.session != uds.SESSION_PROGRAMMING:
                return no(0x7F)
            if r[1] == uds.SECURITY_LEVEL:
                return [ok + r[1:2] + self.SEED.to_bytes(4, "big")]
            good = key_for_seed(self.SEED, SECRET).to_bytes(4, "big")
            return no(0x35) if self.refuse_key or r[2:] != good else [ok + r[1:2]]
        if sid == 0x31:
            rid = int.from_bytes(r[2:4], "big")
            if rid == uds.RID_ERASE:
                self.buffer.clear()
                return [bytes([0x7F, 0x31, 0x78]), self.erase_s, ok + r[1:4] + b"\x00"]
            if rid == uds.RID_CHECK_MEMORY:
                same = zlib.crc32(self.buffer) == int.from_bytes(r[4:8], "big")
                return [ok + r[1:4] + bytes([uds.ROUTINE_OK if same else uds.ROUTINE_FAILED])]
            if self.refuse_dependencies:
                self.prog_error = (0x72, self.refuse_dependencies)
                return no(0x72)
            return [ok + r[1:4] + b"\x00"]
        if sid == 0x34:
            assert r[1:3] == bytes([0x00, uds.ADDRESS_AND_LENGTH_FORMAT])
            self.size = int.from_bytes(r[7:11], "big")
            self.last_block = 0
            return [ok + bytes([uds.LENGTH_FORMAT]) + self.mnbl.to_bytes(2, "big")]
        if sid == 0x36:
            ctr = r[1]
            if ctr == self.mute_counter:
                return []
            if ctr == self.last_block and self.writes:  # a repeat of the last block
                if self.slow_repeat:  # still slow: its answer comes after the next request
                    self.slow_repeat = False
                    return [LATE_REPEAT_S, ok + r[1:2]]
                return [ok + r[1:2]]
            if ctr != (self.last_block + 1) & 0xFF:
                return no(0x73)
            self.buffer += r[2:]
            self.last_block, self.writes = ctr, self.writes + 1
            if self.writes in self.lose:
                self.lose.discard(self.writes)
                return []  # the answer is lost
            if self.writes in self.late:
                self.late.discard(self.writes)
                self.slow_repeat = True
                return [LATE_S, ok + r[1:2]]  # after the client gave up and sent it again
            return [ok + r[1:2]]
        if sid == 0x37:
            return [ok]
        if sid == 0x11:
            if not self.boot_old:
                h = read_header(bytes(self.buffer))
                self.version, self.crc, self.bank = h.version_text, h.payload_crc, 2
            self.boots += 1
            self.session = 1
            self.down_until = time.monotonic() + self.reboot_s
            return [ok + r[1:2]]
        if sid == 0x22:
            did = int.from_bytes(r[1:3], "big")
            values = {uds.DID_SOFTWARE_VERSION: self.version.encode(),
                      uds.DID_IMAGE_CRC: self.crc.to_bytes(4, "big"),
                      uds.DID_ACTIVE_BANK: bytes([self.bank]),
                      uds.DID_BOOT_COUNT: self.boots.to_bytes(4, "big"),
                      uds.DID_BOOT_SOURCE: b"bank a: bank b failed its tag",
                      uds.DID_PROGRAMMING_ERROR: bytes([self.prog_error[0]])
                      + self.prog_error[1].encode(),
                      uds.DID_LIVE_BASE + 3: (42 * 256 + 128).to_bytes(4, "big")}
            return [ok + r[1:3] + values[did]] if did in values else no(0x31)
        if sid == 0x19 and r[1] == 0x02:
            body = b"".join(uds.dtc_number(b).to_bytes(3, "big") + bytes([s])
                            for b, (s, _, _) in self.dtcs.items() if s & r[2])
            return [ok + bytes([0x02, uds.DTC_STATUS_AVAILABILITY]) + body]
        if sid == 0x19 and r[1] == 0x04:
            bit = uds.dtc_bit(int.from_bytes(r[2:5], "big"))
            status, first_ms, value = self.dtcs[bit]
            return [ok + r[1:5] + bytes([status, r[5], 1]) + uds.DID_FREEZE_FRAME.to_bytes(2, "big")
                    + struct.pack(">Ii", first_ms, value)]
        if sid == 0x14:
            self.dtcs.clear()
            return [ok]
        return no(0x11)


_CHANNELS = itertools.count()


@pytest.fixture
def fake(request) -> Iterator[FakeEcu]:
    ecu = FakeEcu(f"fake-{next(_CHANNELS)}", **getattr(request, "param", {}))
    try:
        yield ecu
    finally:
        ecu.close()


def _flash(ecu: FakeEcu, image: Path, **kw):
    return flash("etb", image, DEV_KEY, "virtual", ecu.channel, **kw)


def test_the_whole_sequence_in_order_with_padding_and_read_back(fake, tmp_path):
    image = _image(tmp_path)
    blob, h = image.read_bytes(), read_header(image.read_bytes())
    seen: list[tuple[int, int, int, int]] = []
    r = _flash(fake, image, progress=lambda *a: seen.append(a))
    assert (r.target, r.version, r.crc, r.bank, r.size_bytes) == (
        "etb", "1.2.3", h.payload_crc, "b", len(blob))
    assert (r.blocks, r.retries, r.boot_count) == (2, 0, 8)
    assert r.summary().startswith(f"flashed {image} into etb: version 1.2.3, CRC "
                                  f"0x{h.payload_crc:08x}, bank b, {len(blob)} bytes in ")
    reqs = [q.hex(" ").upper() for q in fake.requests]
    size = len(blob).to_bytes(4, "big").hex(" ").upper()
    crc = zlib.crc32(blob).to_bytes(4, "big").hex(" ").upper()
    key = key_for_seed(FakeEcu.SEED, SECRET).to_bytes(4, "big").hex(" ").upper()
    head = ["22 FD 03", "10 03", "85 02", "28 03 01", "10 02", "27 01", f"27 02 {key}",
            "31 01 FF 00", f"34 00 44 00 00 00 00 {size}"]
    assert reqs[:len(head)] == head
    blocks = fake.requests[len(head):len(head) + 2]
    assert [b[:2] for b in blocks] == [b"\x36\x01", b"\x36\x02"]
    assert b"".join(b[2:] for b in blocks) == blob and len(blocks[0]) == uds.MAX_BLOCK_LENGTH
    tail = reqs[len(head) + 2:]
    assert tail[:4] == ["37", f"31 01 02 02 {crc}", "31 01 FF 01", "11 01"]
    assert tail[4:] == ["22 FD 03", "22 F1 89", "22 FD 01", "22 FD 02"]  # after the reboot
    assert all(len(m.data) == 8 and not m.is_extended_id for m in fake.frames)
    assert bytes(fake.frames[0].data) == bytes.fromhex("03 22 FD 03 CC CC CC CC")
    assert seen[0] == (0, 2, 0, len(blob)) and seen[-1] == (2, 2, len(blob), len(blob))


@pytest.mark.parametrize("fake", [{"mnbl": 3}], indirect=True)
def test_the_block_counter_wraps_from_ff_to_00(fake, tmp_path):
    image = _image(tmp_path)
    r = _flash(fake, image)
    counters = [q[1] for q in fake.requests if q[0] == 0x36]
    assert r.blocks == len(image.read_bytes()) == len(counters)  # one data byte a block
    assert counters[:2] == [1, 2] and counters[254:257] == [0xFF, 0x00, 0x01]


@pytest.mark.parametrize("fake", [{"lose_answers": {2}}], indirect=True)
def test_a_lost_answer_is_repeated_with_the_same_counter(fake, tmp_path):
    r = _flash(fake, _image(tmp_path))
    assert [q[:2] for q in fake.requests if q[0] == 0x36] == [b"\x36\x01", b"\x36\x02",
                                                              b"\x36\x02"]
    assert (r.retries, fake.writes) == (1, 2)


@pytest.mark.parametrize("fake", [{"late_answers": {1}}], indirect=True)
def test_a_late_answer_and_the_answer_to_its_repeat_are_both_taken(fake, tmp_path):
    """A slow ECU (the VM tier's, emulated) answers block 1 after the client's P2: the client
    sends it again, takes the late answer for the repeat, and must not take the repeat's own
    answer, which follows, for block 2's ("unexpected response 76 01")."""
    r = _flash(fake, _image(tmp_path))
    assert [q[:2] for q in fake.requests if q[0] == 0x36] == [b"\x36\x01", b"\x36\x01",
                                                              b"\x36\x02"]
    assert (r.retries, fake.writes) == (1, 2)


@pytest.mark.parametrize("fake", [{"late_answers": {1}}], indirect=True)
def test_a_longer_tester_p2_waits_for_a_slow_answer_instead_of_repeating(fake, tmp_path):
    """``--p2-ms 300``: the answer that comes 100 ms late (after the default P2 of 75 ms) is
    waited for: no repeat, no retry."""
    r = _flash(fake, _image(tmp_path), p2_ms=300)
    assert [q[:2] for q in fake.requests if q[0] == 0x36] == [b"\x36\x01", b"\x36\x02"]
    assert (r.retries, fake.writes) == (0, 2)


@pytest.mark.parametrize("fake", [{"mute_counter": 2}], indirect=True)
def test_a_tester_p2_names_itself_when_it_runs_out(fake, tmp_path):
    with pytest.raises(UdsFailed) as e:
        _flash(fake, _image(tmp_path), p2_ms=40)
    assert str(e.value) == ('hil flash: step "transfer data (36 02, block 2 of 2)": no response '
                            'within 40 ms (--p2-ms) (3 attempts)')


@pytest.mark.parametrize("fake", [{"mute_counter": 2}], indirect=True)
def test_a_block_that_is_never_answered_fails_naming_it_after_two_repeats(fake, tmp_path):
    with pytest.raises(UdsFailed) as e:
        _flash(fake, _image(tmp_path))
    assert str(e.value) == ('hil flash: step "transfer data (36 02, block 2 of 2)": no response '
                            'within 75 ms (P2 50 ms + 25 ms for the bus) (3 attempts)')
    assert [q[:2] for q in fake.requests if q[0] == 0x36] == [b"\x36\x01"] + [b"\x36\x02"] * 3


@pytest.mark.parametrize("fake", [{"refuse_key": True}], indirect=True)
def test_a_refused_key_names_the_send_key_step_and_the_nrc(fake, tmp_path):
    with pytest.raises(UdsFailed) as e:
        _flash(fake, _image(tmp_path))
    assert str(e.value) == ('hil flash: step "security access (27 02)": negative response 0x35 '
                            'invalidKey')
    assert e.value.exit_status == 1 and e.value.nrc == 0x35


@pytest.mark.parametrize("fake", [{"refuse_dependencies": "bad tag"}], indirect=True)
def test_a_refused_image_says_the_ecus_reason(fake, tmp_path):
    with pytest.raises(UdsFailed) as e:
        _flash(fake, _image(tmp_path))
    assert str(e.value) == (
        'hil flash: step "check programming dependencies (31 01 FF01)": negative response 0x72 '
        'generalProgrammingFailure: bad tag')
    assert not any(q[0] == 0x11 for q in fake.requests)  # no reset after a refusal


@pytest.mark.parametrize("fake", [{"boot_old": True}], indirect=True)
def test_an_ecu_that_booted_something_else_fails_with_both(fake, tmp_path):
    image = _image(tmp_path)
    crc = read_header(image.read_bytes()).payload_crc
    with pytest.raises(UdsFailed) as e:
        _flash(fake, image)
    assert str(e.value) == (
        f'hil flash: step "compare with the image": the ECU booted version 1.0.0, CRC '
        f'0x00001111; {image} is version 1.2.3, CRC 0x{crc:08x} (boot source: bank a: bank b '
        f'failed its tag)')


def test_the_cli_prints_the_summary_and_the_progress(fake, tmp_path, capsys):
    image = _image(tmp_path)
    status = cli._main(["flash", "--target", "etb", "--image", str(image), "--transport",
                        "virtual", "--channel", fake.channel])
    out, err = capsys.readouterr()
    assert status == 0, err
    assert out.startswith(f"flashed {image} into etb: version 1.2.3, CRC 0x") and " bank b, " in out
    assert "  download [" in err and "2/2 blocks" in err


def test_diag_reads_dids_live_values_and_dtcs(fake, capsys):
    ch = fake.channel
    assert read_did("etb", "version", "virtual", ch) == "1.0.0"
    values = read_dids("etb", ["crc", "bank", "ETB_STATUS.PositionPct"], "virtual", ch)
    assert [v.text for v in values] == ["0x00001111", "a", "42.5 %"]
    [dtc] = read_dtcs("etb", "virtual", ch)
    assert dtc == DtcReport(uds.dtc_number(3), 0x09, FreezeFrame(1234, 7))
    assert cli._main(["diag", "--target", "etb", "--transport", "virtual", "--channel", ch,
                      "read", "version", "ETB_STATUS.PositionPct"]) == 0
    assert capsys.readouterr().out == "version = 1.0.0\nETB_STATUS.PositionPct = 42.5 %\n"
    assert cli._main(["diag", "--target", "etb", "--transport", "virtual", "--channel", ch,
                      "read-dtc"]) == 0
    name = ETB.ecu.dtc_info[3][0]
    assert f"P1003-00  {name}  status 0x09" in capsys.readouterr().out
    assert cli._main(["diag", "--target", "etb", "--transport", "virtual", "--channel", ch,
                      "clear-dtc"]) == 0
    assert read_dtcs("etb", "virtual", ch) == []
    with pytest.raises(UdsFailed, match=r'step "read 0x1234 \(22 1234\)": negative response '
                                        r'0x31 requestOutOfRange'):
        read_dids("etb", ["0x1234"], "virtual", ch)


def test_a_bus_that_does_not_take_a_frame_is_said_so(monkeypatch):
    """A frame the bus refuses (unixcan: a member's queue full for SEND_TIMEOUT_S) is reported as
    a bus failure, not as a silent ECU, and is not retried."""
    bus = can.Bus(interface="virtual", channel="refusing")

    def refuse(msg: can.Message, timeout: float | None = None) -> None:
        assert timeout is not None  # every send is bounded
        raise can.CanOperationError("unixcan: member 42-0.sock did not take the frame")

    monkeypatch.setattr(bus, "send", refuse)
    try:
        with pytest.raises(UdsFailed) as e:
            read_dids("etb", ["version"], bus=bus)
    finally:
        bus.shutdown()
    assert str(e.value) == ('hil diag: step "read version (22 F189)": cannot send on the bus: '
                            'unixcan: member 42-0.sock did not take the frame')
    assert not e.value.retryable


def test_every_thread_is_gone_after_a_link_closes(fake):
    before = set(threading.enumerate())
    with connect("etb", "virtual", fake.channel) as link:
        assert link.read(resolve_dids(["boots"], ETB)[0]).value == 7
    time.sleep(0.05)
    assert set(threading.enumerate()) - before == set()
