"""``hil flash``: download a calibration image into a running ECU over UDS, then check that the
ECU booted it.

    hil flash --target etb --image out/etb-1.2.3.img --transport unix --channel hil0

The sequence is REFERENCE section 8's, with the numbers of ``firmware.common.uds_defs``:

==========================================  ================================================
``22 FD03``                                 the boot count, to see the reset happen later
``10 03``, ``85 02``, ``28 03 01``          extended session, DTC setting off, normal
                                            messages off
``10 02``, ``27 01`` / ``27 02``            programming session, seed and key (level 0x01)
``31 01 FF00``                              erase the inactive bank (0x78 while it erases)
``34 00 44 <addr> <size>``                  RequestDownload; the reply gives
                                            maxNumberOfBlockLength
``36 <counter> <data>``                     TransferData, counter from 1, FF -> 00
``37``                                      RequestTransferExit
``31 01 0202 <CRC-32>``                     the ECU compares the CRC-32 of what it received
``31 01 FF01``                              the full verification; only then is the bank
                                            bootable
``11 01``                                   hard reset; the ECU boots the newest valid image
``22 FD03``, ``F189``, ``FD01``, ``FD02``   after the reboot: version and payload CRC must be
                                            the file's; the bank it runs from
==========================================  ================================================

Why the checks before any frame: a file that is no image, an image for the other target, or a
bad key file are refused with one line (exit 2) before the ECU leaves its default session. A
sequence that fails on the way leaves the old image active (only FF01 makes the new bank
bootable); the ECU drops the programming session S3 (5 s) after the last request, and with it
(ISO 14229-1) the DTC setting and communication control the tool switched off.

TesterPresent (3E 80) is not sent: the tool never idles in a non-default session. Its longest
silences are the server's own work (erase, verification), which the server covers with 0x78
answers, and S3 restarts with every answer (ISO 14229-2); after ``11 01`` the ECU is in the
default session, where S3 does not apply.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import can
from udsoncan import MemoryLocation
from udsoncan.services import (
    CommunicationControl,
    ControlDTCSetting,
    ECUReset,
    RoutineControl,
)

from canlayer.image import Header, ImageError, crc32, read_header
from firmware.common import uds_defs as uds
from firmware.common.seedkey import key_for_seed, secret_words
from hil.errors import RunError
from hil.tester.diag import (
    BANK_NAMES,
    FIXED_BY_NUMBER,
    P2_CLIENT_MS,
    REQUEST_TIMEOUT_S,
    UdsFailed,
    UdsLink,
    check_p2,
    check_timeout,
    connect,
    programming_error_text,
)
from hil.tester.image import image_target, key_from, read_image_file

TOOL = "hil flash"
#: a TransferData whose answer is lost is sent again with the same block counter at most this
#: often (ISO 14229-1 14.5: the server answers a repeat of the last block without writing it
#: twice); a negative response is the server's verdict and is never repeated
TRANSFER_RETRIES = 2
#: how often the tool asks for the boot count while the ECU reboots after ``11 01``
REBOOT_POLL_S = P2_CLIENT_MS / 1000
SEED_BYTES = 4  # uds_defs.SECURITY_LEVEL: a 4-byte seed, a 4-byte key (seedkey: U32)
ISOTP_MAX_PAYLOAD = 4095  # ISO 15765-2 classic: the largest request a first frame announces
#: negative responses of 31 01 FF01 that come with a reason in DID_PROGRAMMING_ERROR
NRC_WITH_REASON = (0x72, 0x22)  # generalProgrammingFailure, conditionsNotCorrect
NRC_BUSY = 0x21  # busyRepeatRequest: a booting ECU may say it

#: RequestDownload's addressAndLengthFormatIdentifier: the low nibble is the address's bytes,
#: the high nibble the size's (ISO 14229-1 table H.1)
ADDRESS_BITS = 8 * (uds.ADDRESS_AND_LENGTH_FORMAT & 0xF)
SIZE_BITS = 8 * (uds.ADDRESS_AND_LENGTH_FORMAT >> 4)

#: ``progress(blocks_done, blocks_total, bytes_done, bytes_total)``
Progress = Callable[[int, int, int, int], None]


@dataclass(frozen=True)
class FlashResult:
    """What ``hil flash`` did and what the ECU reported after its reboot."""

    image: str
    target: str
    version: str  # DID_SOFTWARE_VERSION after the reboot (equal to the image's)
    crc: int  # DID_IMAGE_CRC after the reboot (equal to the image header's payload CRC)
    bank: str | None  # DID_ACTIVE_BANK: "a" or "b"
    size_bytes: int
    blocks: int
    retries: int  # TransferData blocks sent again after a lost answer
    boot_count: int
    elapsed_s: float

    def summary(self) -> str:
        bank = self.bank if self.bank is not None else "none"
        return (f"flashed {self.image} into {self.target}: version {self.version}, CRC "
                f"0x{self.crc:08x}, bank {bank}, {self.size_bytes} bytes in "
                f"{self.elapsed_s:.1f} s")


class ProgressBar:
    """The download's progress on stderr: redrawn in place on a terminal, otherwise one line a
    second (as ``hil run``'s progress lines) and the last one."""

    WIDTH = 30
    EVERY_S = 1.0  # not a terminal: one line a second
    REDRAW_S = 0.05  # a terminal: at most 20 redraws a second

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self.last = -math.inf
        self.open_line = False

    def __call__(self, blocks: int, n_blocks: int, done: int, total: int) -> None:
        now = time.monotonic()
        final = blocks >= n_blocks
        if not final and now - self.last < (self.REDRAW_S if self.tty else self.EVERY_S):
            return
        self.last = now
        filled = self.WIDTH * done // total if total else self.WIDTH
        text = (f"  download [{'#' * filled}{'.' * (self.WIDTH - filled)}] {blocks}/{n_blocks} "
                f"blocks, {done}/{total} bytes, {now - self.t0:.1f} s")
        if self.tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
            self.open_line = not final
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """End a line left open (an error or Ctrl-C in the middle of the download)."""
        if self.open_line:
            self.stream.write("\n")
            self.stream.flush()
            self.open_line = False


def load_image(target: str, image_path: str | Path) -> tuple[bytes, Header]:
    """The image file's bytes and header, checked before anything is sent: a file that is no
    image (``canlayer.image.read_header``), or one for another target, is a RunError."""
    blob = read_image_file(Path(image_path))
    try:
        header = read_header(blob)
    except ImageError as exc:
        raise RunError(f"{image_path}: {exc}") from None
    if header.target != target:
        raise RunError(f"{image_path}: an image for {header.target}, not for {target} "
                       f"(--target {header.target} flashes it there)")
    return blob, header


def _routine(link: UdsLink, rid: int, data: bytes | None = None) -> bytes:
    """RoutineControl startRoutine (31 01): the routine's status record."""
    r = link.client.routine_control(rid, RoutineControl.ControlType.startRoutine, data)
    assert r is not None
    return bytes(r.service_data.routine_status_record or b"")


def _check_routine_ok(link: UdsLink, record: bytes, what: str) -> None:
    if record and record[0] != uds.ROUTINE_OK:
        status = "ROUTINE_FAILED" if record[0] == uds.ROUTINE_FAILED else "unknown"
        raise link.fail(f"{what} (routine status 0x{record[0]:02X} {status})")


def _programming_error(link: UdsLink, nrc: int | None) -> str:
    """The reason the ECU gives for a refused download (DID_PROGRAMMING_ERROR: its NRC, said
    only when it is not ``nrc``, and its text), or why it could not be read."""
    step = link.label
    try:
        code, reason = link.read(FIXED_BY_NUMBER[uds.DID_PROGRAMMING_ERROR]).value
        text = reason if code == nrc and reason else programming_error_text((code, reason))
    except UdsFailed as exc:
        text = f"(its reason unreadable: {exc.reason})"
    link.label = step
    return text


def download(link: UdsLink, blob: bytes, max_block_length: int,
             progress: Progress | None = None) -> tuple[int, int]:
    """TransferData (0x36) of ``blob`` in blocks of ``max_block_length - 2`` bytes (the
    0x74 reply's maxNumberOfBlockLength counts the SID and the counter). A block whose answer
    is lost is sent again with the same counter, at most ``TRANSFER_RETRIES`` times. Returns
    ``(blocks, retries)``."""
    per_block = min(max_block_length, ISOTP_MAX_PAYLOAD) - 2
    if per_block < 1:
        raise link.fail(f"maxNumberOfBlockLength {max_block_length}: no room for data")
    n = max(1, -(-len(blob) // per_block))
    retries = 0
    if progress is not None:
        progress(0, n, 0, len(blob))
    for i in range(n):
        counter = (i + 1) & 0xFF  # blockSequenceCounter: from 1, FF -> 00 (ISO 14229-1 14.5)
        chunk = blob[i * per_block:(i + 1) * per_block]
        label = f"transfer data (36 {counter:02X}, block {i + 1} of {n})"
        for attempt in range(TRANSFER_RETRIES + 1):
            try:
                with link.step(label):
                    link.client.transfer_data(counter, chunk)
                break
            except UdsFailed as exc:
                if not exc.retryable:
                    raise
                if attempt == TRANSFER_RETRIES:
                    raise exc.with_reason(f"{exc.reason} ({attempt + 1} attempts)") from None
                retries += 1
        if attempt:
            # The answer taken may have been a late one to an earlier send of this block; the
            # ECU answers every send (a repeat "answered, not written"), so as many answers as
            # there were repeats may still come: each is waited for (P2) and dropped, else it
            # would be taken for the next block's ("unexpected response 76 <this counter>").
            link.drop_late_answers(attempt, link.p2_ms / 1000)
        if progress is not None:
            progress(i + 1, n, min((i + 1) * per_block, len(blob)), len(blob))
    return n, retries


def wait_for_reboot(link: UdsLink, boots_before: int, timeout_s: float) -> int:
    """Poll the boot count (22 FD03) until it changes: the ECU has reset and runs again. A
    poll that gets no answer, or busyRepeatRequest, is repeated until ``timeout_s``."""
    spec = FIXED_BY_NUMBER[uds.DID_BOOT_COUNT]
    label = f"wait for the reboot (22 {spec.number:04X})"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            boots = link.read(spec, label).value
            if boots != boots_before:
                return int(boots)
        except UdsFailed as exc:
            if not (exc.retryable or exc.nrc == NRC_BUSY):
                raise
        if time.monotonic() >= deadline:
            raise link.fail(f"the ECU did not come back within {timeout_s:g} s of the reset "
                            f"(boot count still {boots_before})")
        time.sleep(REBOOT_POLL_S)


def program(link: UdsLink, blob: bytes, secret: tuple[int, int, int, int],
            progress: Progress | None = None) -> dict[str, Any]:
    """The programming sequence (module docstring) on an open link, up to and including the
    reboot and the read-back. Returns what the ECU reports after the reboot."""
    c = link.client
    boots_before = link.read(FIXED_BY_NUMBER[uds.DID_BOOT_COUNT],
                             f"read boot count (22 {uds.DID_BOOT_COUNT:04X})").value
    with link.step(f"extended session (10 {uds.SESSION_EXTENDED:02X})"):
        c.change_session(uds.SESSION_EXTENDED)
    with link.step(f"DTC setting off (85 {ControlDTCSetting.SettingType.off:02X})"):
        c.control_dtc_setting(ControlDTCSetting.SettingType.off)
    comm = CommunicationControl.ControlType.disableRxAndTx
    normal = 0x01  # communicationType: normal communication messages, every subnet
    with link.step(f"communication control (28 {comm:02X} {normal:02X})"):
        c.communication_control(comm, normal)
    with link.step(f"programming session (10 {uds.SESSION_PROGRAMMING:02X})"):
        c.change_session(uds.SESSION_PROGRAMMING)

    level = uds.SECURITY_LEVEL
    send_key_label = f"security access (27 {level + 1:02X})"

    def security_algo(level: int, seed: bytes, params: Any) -> bytes:  # udsoncan's hook
        link.label = send_key_label  # the seed came: what fails from here is the key
        if len(seed) != SEED_BYTES:
            raise link.fail(f"a seed of {len(seed)} bytes, {SEED_BYTES} expected")
        key = key_for_seed(int.from_bytes(seed, "big"), secret)
        return key.to_bytes(SEED_BYTES, "big")

    c.set_config("security_algo", security_algo)
    with link.step(f"security access (27 {level:02X})"):
        c.unlock_security_access(level)

    with link.step(f"erase (31 01 {uds.RID_ERASE:04X})"):
        _check_routine_ok(link, _routine(link, uds.RID_ERASE), "the erase failed")
    location = MemoryLocation(uds.MEMORY_ADDRESS, len(blob), address_format=ADDRESS_BITS,
                              memorysize_format=SIZE_BITS)
    with link.step(f"request download (34 00 {uds.ADDRESS_AND_LENGTH_FORMAT:02X})"):
        r = c.request_download(location)
        assert r is not None
        max_block_length = int(r.service_data.max_length)
    blocks, retries = download(link, blob, max_block_length, progress)
    with link.step("transfer exit (37)"):
        c.request_transfer_exit()
    crc = crc32(blob)
    with link.step(f"check memory (31 01 {uds.RID_CHECK_MEMORY:04X})"):
        record = _routine(link, uds.RID_CHECK_MEMORY, crc.to_bytes(4, "big"))
        _check_routine_ok(link, record, f"the ECU's CRC-32 of the download is not the "
                                        f"file's 0x{crc:08x}")
    try:
        with link.step(f"check programming dependencies (31 01 {uds.RID_CHECK_DEPENDENCIES:04X})"):
            record = _routine(link, uds.RID_CHECK_DEPENDENCIES)
            _check_routine_ok(link, record, "the image was refused")
    except UdsFailed as exc:
        if exc.nrc in NRC_WITH_REASON or (exc.nrc is None and not exc.retryable):
            raise exc.with_reason(f"{exc.reason}: {_programming_error(link, exc.nrc)}") from None
        raise
    with link.step(f"hard reset (11 {ECUReset.ResetType.hardReset:02X})"):
        c.ecu_reset(ECUReset.ResetType.hardReset)
    boots = wait_for_reboot(link, boots_before, link.timeout_s)
    after = {uds.DID_SOFTWARE_VERSION: "", uds.DID_IMAGE_CRC: 0, uds.DID_ACTIVE_BANK: 0}
    for did in after:
        spec = FIXED_BY_NUMBER[did]
        after[did] = link.read(spec, f"read back {spec.name} (22 {did:04X})").value
    bank = after[uds.DID_ACTIVE_BANK]
    return {"version": after[uds.DID_SOFTWARE_VERSION], "crc": after[uds.DID_IMAGE_CRC],
            "bank": BANK_NAMES.get(bank, f"#{bank}"),
            "blocks": blocks, "retries": retries, "boot_count": boots}


def flash(target: str, image_path: str | Path, key_path: str | Path | None = None,
          transport: str = "auto", channel: str | None = None,
          progress: Progress | None = None, *, timeout_s: float = REQUEST_TIMEOUT_S,
          bus: can.BusABC | None = None, p2_ms: int = P2_CLIENT_MS) -> FlashResult:
    """Flash ``image_path`` into ``target``'s ECU and check that it booted it.

    ``key_path``: the project key file (default ``keys/dev.key``), from which the seed/key
    secret is derived. ``bus``: a bus of the caller's (stays open) instead of ``transport`` and
    ``channel``. ``p2_ms``: the tester's P2 (``--p2-ms``), for an ECU slower than its own.
    Bad input: RunError (exit 2); a failed step or an ECU that booted something else:
    :class:`~hil.tester.diag.UdsFailed` (exit 1)."""
    image_target(target)
    check_timeout(timeout_s)
    check_p2(p2_ms)
    blob, header = load_image(target, image_path)
    secret = secret_words(key_from(None if key_path is None else str(key_path)), target)
    t0 = time.monotonic()
    with connect(target, transport, channel, timeout_s=timeout_s, tool=TOOL, bus=bus,
                 p2_ms=p2_ms) as link:
        got = program(link, blob, secret, progress)
        if got["version"] != header.version_text or got["crc"] != header.payload_crc:
            source = FIXED_BY_NUMBER[uds.DID_BOOT_SOURCE]
            try:
                why = link.read(source, f"read back {source.name} (22 {source.number:04X})").text
            except UdsFailed as exc:
                why = f"unreadable: {exc.reason}"
            link.label = "compare with the image"
            raise link.fail(f"the ECU booted version {got['version']}, CRC 0x{got['crc']:08x}; "
                            f"{image_path} is version {header.version_text}, CRC "
                            f"0x{header.payload_crc:08x} (boot source: {why})")
    return FlashResult(str(image_path), target, got["version"], got["crc"], got["bank"],
                       len(blob), got["blocks"], got["retries"], got["boot_count"],
                       time.monotonic() - t0)


def cmd_flash(args: Any) -> int:
    bar = ProgressBar()
    try:
        r = flash(args.target, args.image, args.key, args.transport, args.channel, bar,
                  timeout_s=args.timeout_s, p2_ms=args.p2_ms)
    finally:
        bar.end()
    print(r.summary())
    if r.retries:
        print(f"  ({r.retries} block{'' if r.retries == 1 else 's'} sent again after a lost "
              "answer)", file=sys.stderr)
    return 0

