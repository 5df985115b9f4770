"""The ECU's UDS server (ISO 14229-1) on its ISO-TP channel, one 1 ms tick at a time.

What a workshop tester and a flash tool talk to: sessions (0x10), TesterPresent (0x3E) with the
S3 timeout, SecurityAccess (0x27: XTEA seed/key, attempt counter, lockout delay),
CommunicationControl (0x28), ControlDTCSetting (0x85), RoutineControl (0x31: erase, check
memory, check programming dependencies), the download (0x34, 0x36, 0x37), ECUReset (0x11),
ReadDataByIdentifier (0x22), ReadDTCInformation (0x19) and ClearDiagnosticInformation (0x14).
The numbers both sides use are in ``uds_defs``.

The server keeps the protocol: which request is allowed in which session and state, and which
negative response code (NRC) a misuse gets, checked in the order of ISO 14229-1 figure 5
(service, session, length, sub-function, security, sequence, range). What a request *does* to
the ECU goes through a :class:`DiagPort` the ECU adapter provides (``firmware.node``): the
application's safe state, the reset, the DTC memory, the identifiers, and the flash driver
(the NVM banks of ``firmware.boot``).

Timing, all in ticks (no clock): a request is answered in the tick after it is complete (P2 is
50 ms); the erase takes ``ERASE_MS`` and is answered at once with 0x78 (response pending),
repeated every ``PENDING_EVERY_MS``, then the final answer; the dependency check (0xFF01,
which verifies the whole image) is answered with 0x78 at once too and runs in the next tick,
so that a slow CPU's check never lets the tester's P2 expire; a request during either gets
0x21 (busyRepeatRequest). A non-default session without a request for ``S3_MS`` drops to the
default session (leaving the programming session resets the ECU). A reset requested by 0x11
happens once its positive response is on the bus.

Cost: in the default session a tick with no request does a few comparisons; a request costs
one handler call. Only the programming session calls the flash driver, whose file writes take
milliseconds: the control tasks are stopped then.
"""
# fxp: tick

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from canlayer.intwidth import I32, I64, U8, U16, U32
from firmware.common import uds_defs as d
from firmware.common.isotp import IsoTpServer
from firmware.common.seedkey import key_for_seed, next_seed

# negative response codes (ISO 14229-1 annex A.1)
NRC_GENERAL_REJECT = 0x10
NRC_SERVICE_NOT_SUPPORTED = 0x11
NRC_SUBFUNCTION_NOT_SUPPORTED = 0x12
NRC_INCORRECT_LENGTH = 0x13
NRC_BUSY_REPEAT = 0x21
NRC_CONDITIONS_NOT_CORRECT = 0x22
NRC_REQUEST_SEQUENCE_ERROR = 0x24
NRC_OUT_OF_RANGE = 0x31
NRC_SECURITY_DENIED = 0x33
NRC_INVALID_KEY = 0x35
NRC_EXCEEDED_ATTEMPTS = 0x36
NRC_DELAY_NOT_EXPIRED = 0x37
NRC_UPLOAD_DOWNLOAD_NOT_ACCEPTED = 0x70
NRC_TRANSFER_SUSPENDED = 0x71
NRC_PROGRAMMING_FAILURE = 0x72
NRC_WRONG_BLOCK_COUNTER = 0x73
NRC_PENDING = 0x78
NRC_SUBFUNCTION_NOT_IN_SESSION = 0x7E
NRC_SERVICE_NOT_IN_SESSION = 0x7F
# a functional request that is not supported gets no answer at all (ISO 14229-1 7.5)
SILENT_ON_FUNCTIONAL = (NRC_SERVICE_NOT_SUPPORTED, NRC_SUBFUNCTION_NOT_SUPPORTED,
                        NRC_OUT_OF_RANGE, NRC_SERVICE_NOT_IN_SESSION,
                        NRC_SUBFUNCTION_NOT_IN_SESSION)

SUPPRESS_BIT = 0x80  # suppressPosRspMsgIndicationBit of a sub-function byte
POSITIVE = 0x40  # a positive response's SID is the request's plus this
NEGATIVE = 0x7F

DTC_SUB_COUNT, DTC_SUB_BY_MASK, DTC_SUB_SNAPSHOT, DTC_SUB_SUPPORTED = 0x01, 0x02, 0x04, 0x0A
DTC_FORMAT_14229 = 0x01  # DTCFormatIdentifier of a 0x19 01 answer: ISO 14229-1 DTC format
MAX_DIDS_PER_READ = 8


class Refused(Exception):
    """A request refused with ``nrc`` (handlers raise it; the server answers 7F SID NRC)."""

    def __init__(self, nrc: int) -> None:
        self.nrc = nrc


@dataclass
class DiagPort:
    """What the server does to the ECU (the adapter's side, ``firmware.node``).

    ``programming(on)`` stops the control tasks (actuator safe) or not; ``reset()`` reboots the
    ECU; ``comm_tx(on)`` switches the normal transmit messages; ``dtc_setting(on)`` lets the
    application latch new DTCs or not; ``read_did(did)`` returns the identifier's bytes or None;
    ``dtcs()`` is ``[(bit, first_ms, freeze_value)]`` of the latched DTCs, ``clear_dtcs()``
    clears them; ``supported_dtcs()`` the bits the application can set.
    The flash driver: ``erase()``, ``write(offset, data)`` (raises ``ValueError`` with a reason),
    ``erase`` and ``write`` raise ``ValueError`` (with a reason) when the memory refuses,
    ``download_crc()`` (CRC-32 of what was written), ``commit()`` (None when the image verified,
    else ``(nrc, reason)``), ``max_download`` bytes.
    """

    programming: Callable[[bool], None]
    reset: Callable[[], None]
    comm_tx: Callable[[bool], None]
    dtc_setting: Callable[[bool], None]
    read_did: Callable[[int], bytes | None]
    dtcs: Callable[[], list[tuple[int, int, int]]]
    clear_dtcs: Callable[[], None]
    supported_dtcs: Callable[[], list[int]]
    erase: Callable[[], None]
    write: Callable[[int, bytes], None]
    download_crc: Callable[[], int]
    commit: Callable[[], tuple[int, str] | None]
    max_download: int


def _u16(b: bytes, i: int) -> U16:
    return (b[i] << 8) | b[i + 1]


def _u32(b: bytes, i: int) -> U32:
    return (b[i] << 24) | (b[i + 1] << 16) | (b[i + 2] << 8) | b[i + 3]


def _be(value: I64, n: int) -> bytes:
    return (value & ((1 << (8 * n)) - 1)).to_bytes(n, "big")


class UdsServer:
    """One ECU's UDS server (see the module docstring). ``secret`` is the seed/key secret
    (``seedkey.secret_words``), ``seed_state`` the seed generator's non-zero start."""

    session: U8
    s3_left_ticks: I32
    attempts: U8
    lockout_left_ticks: I32
    busy_left_ticks: I32
    busy_rid: I32
    pending_left_ticks: I32
    seed: U32
    seed_state: U32
    block_counter: U8
    download_size: I32
    download_offset: I32

    def __init__(self, isotp: IsoTpServer, port: DiagPort, secret: tuple[U32, U32, U32, U32],
                 seed_state: U32) -> None:
        self.isotp = isotp
        self.port = port
        self.secret = secret
        self.seed_state = seed_state & 0xFFFF_FFFF or 1
        self.session = d.SESSION_DEFAULT
        self.s3_left_ticks = 0
        self.unlocked = False
        self.seed = 0  # the seed handed out and not yet answered (0: none)
        self.attempts = 0
        self.lockout_left_ticks = 0
        self.busy_left_ticks = 0  # the long routine in progress (erase or dependency check)
        self.busy_rid = 0  # ... which one
        self.pending_left_ticks = 0  # until the next 0x78
        self.erased = False  # the inactive bank was erased in this programming session
        self.downloading = False  # between an accepted 0x34 and its 0x37
        self.downloaded = False  # a download was completed by 0x37 (not yet committed)
        self.block_counter = 0  # the last block accepted (0: none yet)
        self.download_size = 0
        self.download_offset = 0
        self.reset_pending = False
        self.programming_error = b"\x00"  # NRC + reason of the last refused download
        self.requests = 0
        self.negative = 0
        self.port_errors = 0  # requests the ECU's side failed on (answered 0x10)
        self.handlers: dict[int, Callable[[bytes], bytes | None]] = {
            0x10: self._session_control, 0x3E: self._tester_present,
            0x27: self._security_access, 0x28: self._communication_control,
            0x85: self._control_dtc_setting, 0x11: self._ecu_reset,
            0x22: self._read_data, 0x19: self._read_dtc, 0x14: self._clear_dtc,
            0x31: self._routine_control, 0x34: self._request_download,
            0x36: self._transfer_data, 0x37: self._transfer_exit,
        }

    # ------------------------------------------------------------------ the tick
    def on_frame(self, can_id: int, data: bytes) -> bool:
        """Receive interrupt: True if the frame belongs to this server's channel."""
        return self.isotp.on_frame(can_id, data)

    def tick(self) -> list[tuple[int, bytes]]:
        """One tick: the channel's frames to send; handles at most one request."""
        if (self.isotp.idle and self.session == d.SESSION_DEFAULT and not self.reset_pending
                and self.lockout_left_ticks == 0 and self.busy_left_ticks == 0):
            return []  # the default session's usual tick: no request, no timer running
        out = self.isotp.tick()
        if self.lockout_left_ticks > 0:
            self.lockout_left_ticks -= 1
        if self.busy_left_ticks > 0:
            self._busy_tick()
        req = self.isotp.take_request()
        if req is not None:
            self._request(req[0], req[1])
        elif self.session != d.SESSION_DEFAULT and self.busy_left_ticks == 0:
            self.s3_left_ticks -= 1
            if self.s3_left_ticks <= 0:
                self._to_session(d.SESSION_DEFAULT)
        if self.reset_pending and not self.isotp.tx_busy:
            self.reset_pending = False
            self.port.reset()
        return out

    def _busy_tick(self) -> None:
        self.busy_left_ticks -= 1
        if self.busy_left_ticks == 0 and self.busy_rid == d.RID_CHECK_DEPENDENCIES:
            self._answer(self._check_dependencies())
            return
        if self.busy_left_ticks == 0:
            try:
                self.port.erase()
            except ValueError:
                self._answer(bytes((NEGATIVE, 0x31, NRC_PROGRAMMING_FAILURE)))
                return
            self.erased = True
            self._answer(bytes((0x71, 0x01)) + _be(d.RID_ERASE, 2) + bytes((d.ROUTINE_OK,)))
            return
        self.pending_left_ticks -= 1
        if self.pending_left_ticks <= 0:
            self.pending_left_ticks = d.PENDING_EVERY_MS
            self._answer(bytes((NEGATIVE, 0x31, NRC_PENDING)))

    def _request(self, req: bytes, functional: bool) -> None:
        self.requests += 1
        self.s3_left_ticks = d.S3_MS
        sid = req[0]
        if self.busy_left_ticks > 0:
            self._negative(sid, NRC_BUSY_REPEAT, functional)
            return
        handler = self.handlers.get(sid)
        try:
            if handler is None:
                raise Refused(NRC_SERVICE_NOT_SUPPORTED)
            answer = handler(req)
        except Refused as r:
            self._negative(sid, r.nrc, functional)
            return
        except Exception:  # noqa: BLE001 - the port failed (a disk error): never the tick
            self.port_errors += 1
            self._negative(sid, NRC_GENERAL_REJECT, functional)
            return
        if answer is not None:
            self._answer(answer)

    def _negative(self, sid: int, nrc: int, functional: bool) -> None:
        self.negative += 1
        if functional and nrc in SILENT_ON_FUNCTIONAL:
            return
        self._answer(bytes((NEGATIVE, sid, nrc)))

    def _answer(self, payload: bytes) -> None:
        self.isotp.send(payload)

    # ------------------------------------------------------------------ checks
    def _need(self, req: bytes, n: int, at_least: bool = False) -> None:
        if len(req) < n or (len(req) != n and not at_least):
            raise Refused(NRC_INCORRECT_LENGTH)

    def _in_session(self, *sessions: int) -> None:
        if self.session not in sessions:
            raise Refused(NRC_SERVICE_NOT_IN_SESSION)

    def _positive(self, req: bytes, body: bytes) -> bytes | None:
        """The positive answer to a request with a sub-function, unless it asked for none."""
        if req[1] & SUPPRESS_BIT:
            return None
        return bytes((req[0] + POSITIVE, req[1] & 0x7F)) + body

    # ------------------------------------------------------------------ 0x10, 0x3E, 0x11
    def _session_control(self, req: bytes) -> bytes | None:
        self._need(req, 2)
        sub = req[1] & 0x7F
        if sub not in d.SESSION_NAMES:
            raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if sub == d.SESSION_PROGRAMMING and self.session == d.SESSION_DEFAULT:
            raise Refused(NRC_SUBFUNCTION_NOT_IN_SESSION)  # programming only from extended
        answer = self._positive(req, _be(d.P2_MS, 2) + _be(d.P2_STAR_MS // 10, 2))
        self._to_session(sub)
        return answer

    def _to_session(self, session: int) -> None:
        """Every session change locks the ECU again; leaving programming resets it."""
        was = self.session
        self.session = session
        self.s3_left_ticks = d.S3_MS
        self.unlocked = False
        self.seed = 0
        if session == d.SESSION_PROGRAMMING and was != d.SESSION_PROGRAMMING:
            self.port.programming(True)
        elif was == d.SESSION_PROGRAMMING and session != d.SESSION_PROGRAMMING:
            self.reset_pending = True  # the downloaded image (if any) boots, or the old one
        if session == d.SESSION_DEFAULT and was != d.SESSION_DEFAULT:
            self.port.comm_tx(True)  # what the extended session switched off comes back
            self.port.dtc_setting(True)

    def _tester_present(self, req: bytes) -> bytes | None:
        self._need(req, 2)
        if req[1] & 0x7F:
            raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)
        return self._positive(req, b"")

    def _ecu_reset(self, req: bytes) -> bytes | None:
        self._need(req, 2)
        if req[1] & 0x7F not in (0x01, 0x03):  # hardReset, softReset: the same here
            raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)
        self.reset_pending = True
        return self._positive(req, b"")

    # ------------------------------------------------------------------ 0x27
    def _security_access(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_EXTENDED, d.SESSION_PROGRAMMING)
        self._need(req, 2, at_least=True)
        sub = req[1] & 0x7F
        if sub == d.SECURITY_LEVEL:
            self._need(req, 2)
            if self.lockout_left_ticks > 0:
                raise Refused(NRC_DELAY_NOT_EXPIRED)
            if self.unlocked:
                return self._positive(req, _be(0, 4))  # a zero seed: already unlocked
            self.seed_state = next_seed(self.seed_state)
            self.seed = self.seed_state
            return self._positive(req, _be(self.seed, 4))
        if sub == d.SECURITY_LEVEL + 1:
            self._need(req, 6)
            if self.lockout_left_ticks > 0:
                raise Refused(NRC_DELAY_NOT_EXPIRED)
            if self.seed == 0:
                raise Refused(NRC_REQUEST_SEQUENCE_ERROR)  # a key without a seed
            seed: U32 = self.seed
            self.seed = 0  # one key per seed
            if _u32(req, 2) != key_for_seed(seed, self.secret):
                self.attempts += 1
                if self.attempts >= d.SECURITY_ATTEMPTS:
                    # After the delay one more wrong key starts it again (brute force pays
                    # the whole delay per key).
                    self.attempts = d.SECURITY_ATTEMPTS - 1
                    self.lockout_left_ticks = d.SECURITY_LOCKOUT_MS
                    raise Refused(NRC_EXCEEDED_ATTEMPTS)
                raise Refused(NRC_INVALID_KEY)
            self.attempts = 0
            self.unlocked = True
            return self._positive(req, b"")
        raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)

    # ------------------------------------------------------------------ 0x28, 0x85
    def _communication_control(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_EXTENDED, d.SESSION_PROGRAMMING)
        self._need(req, 3)
        sub = req[1] & 0x7F
        if sub not in (0x00, 0x01, 0x02, 0x03):
            raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)
        if req[2] & 0x03 == 0 or req[2] & 0xFC:
            raise Refused(NRC_OUT_OF_RANGE)  # normal (1), network management (2) or both (3)
        if req[2] & 0x01:
            # disable Tx: sub-functions 01 (enableRxAndDisableTx) and 03 (disableRxAndTx).
            # Rx stays on: what the ECU receives is its plant's I/O, unused while programming.
            self.port.comm_tx(sub in (0x00, 0x02))
        return self._positive(req, b"")

    def _control_dtc_setting(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_EXTENDED, d.SESSION_PROGRAMMING)
        self._need(req, 2)
        sub = req[1] & 0x7F
        if sub not in (0x01, 0x02):
            raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)
        self.port.dtc_setting(sub == 0x01)
        return self._positive(req, b"")

    # ------------------------------------------------------------------ 0x22
    def _read_data(self, req: bytes) -> bytes | None:
        n = len(req) - 1
        if n < 2 or n % 2 or n // 2 > MAX_DIDS_PER_READ:
            raise Refused(NRC_INCORRECT_LENGTH)
        out = bytearray((0x62,))
        for i in range(1, len(req), 2):
            did = _u16(req, i)
            data = self._did(did)
            if data is None:
                raise Refused(NRC_OUT_OF_RANGE)
            out += _be(did, 2) + data
        return bytes(out)

    def _did(self, did: int) -> bytes | None:
        if did == d.DID_PROGRAMMING_ERROR:
            return self.programming_error
        return self.port.read_did(did)

    # ------------------------------------------------------------------ 0x19, 0x14
    def _read_dtc(self, req: bytes) -> bytes | None:
        self._need(req, 2, at_least=True)
        sub = req[1] & 0x7F
        status = d.DTC_STATUS_TEST_FAILED | d.DTC_STATUS_CONFIRMED  # latched: failed, confirmed
        if sub in (DTC_SUB_COUNT, DTC_SUB_BY_MASK):
            self._need(req, 3)
            hits = [r for r in self.port.dtcs() if status & req[2]]
            head = bytes((0x59, sub, d.DTC_STATUS_AVAILABILITY))
            if sub == DTC_SUB_COUNT:
                return head + bytes((DTC_FORMAT_14229,)) + _be(len(hits), 2)
            return head + b"".join(_be(d.dtc_number(bit), 3) + bytes((status,))
                                   for bit, _, _ in hits)
        if sub == DTC_SUB_SUPPORTED:
            self._need(req, 2)
            latched = {bit for bit, _, _ in self.port.dtcs()}
            return bytes((0x59, sub, d.DTC_STATUS_AVAILABILITY)) + b"".join(
                _be(d.dtc_number(bit), 3) + bytes((status if bit in latched else 0,))
                for bit in self.port.supported_dtcs())
        if sub == DTC_SUB_SNAPSHOT:
            self._need(req, 6)
            number, record = (req[2] << 16) | _u16(req, 3), req[5]
            bit = d.dtc_bit(number)
            if bit is None or bit not in self.port.supported_dtcs():
                raise Refused(NRC_OUT_OF_RANGE)
            if record not in (d.DTC_SNAPSHOT_RECORD, 0xFF):
                raise Refused(NRC_OUT_OF_RANGE)
            found = [r for r in self.port.dtcs() if r[0] == bit]
            head = bytes((0x59, sub)) + _be(number, 3)
            if not found:
                return head + b"\x00"  # a DTC not set: no snapshot record
            _, first_ms, value = found[0]
            return (head + bytes((status, d.DTC_SNAPSHOT_RECORD, 1))
                    + _be(d.DID_FREEZE_FRAME, 2) + _be(first_ms, 4) + _be(value, 4))
        raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)

    def _clear_dtc(self, req: bytes) -> bytes | None:
        self._need(req, 4)
        group = (req[1] << 16) | _u16(req, 2)
        if group != d.DTC_GROUP_ALL:
            bit = d.dtc_bit(group)
            if bit is None or bit not in self.port.supported_dtcs():
                raise Refused(NRC_OUT_OF_RANGE)
        self.port.clear_dtcs()  # one DTC memory: a group of one clears it whole too
        return b"\x54"

    # ------------------------------------------------------------------ 0x31
    def _routine_control(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_EXTENDED, d.SESSION_PROGRAMMING)
        self._need(req, 4, at_least=True)
        if req[1] & 0x7F != 0x01:
            raise Refused(NRC_SUBFUNCTION_NOT_SUPPORTED)  # startRoutine only
        rid = _u16(req, 2)
        if rid not in (d.RID_ERASE, d.RID_CHECK_MEMORY, d.RID_CHECK_DEPENDENCIES):
            raise Refused(NRC_OUT_OF_RANGE)
        if self.session != d.SESSION_PROGRAMMING:
            raise Refused(NRC_CONDITIONS_NOT_CORRECT)  # the flash routines need programming
        if not self.unlocked:
            raise Refused(NRC_SECURITY_DENIED)
        head = bytes((0x71, 0x01)) + _be(rid, 2)
        if rid == d.RID_ERASE:
            self._need(req, 4)
            self.downloading = self.downloaded = self.erased = False
            self.busy_left_ticks = d.ERASE_MS
            self.busy_rid = rid
            self.pending_left_ticks = d.PENDING_EVERY_MS
            return bytes((NEGATIVE, 0x31, NRC_PENDING))
        if rid == d.RID_CHECK_MEMORY:
            self._need(req, 8)
            if not self.downloaded:
                raise Refused(NRC_REQUEST_SEQUENCE_ERROR)
            ok = self.port.download_crc() == _u32(req, 4)
            return head + bytes((d.ROUTINE_OK if ok else d.ROUTINE_FAILED,))
        self._need(req, 4)
        if not self.downloaded:
            raise Refused(NRC_REQUEST_SEQUENCE_ERROR)
        self.downloaded = self.erased = False  # a verdict either way: erase before the next
        self.busy_left_ticks = 1  # the check runs in the next tick, after this 0x78
        self.busy_rid = rid
        self.pending_left_ticks = d.PENDING_EVERY_MS
        return bytes((NEGATIVE, 0x31, NRC_PENDING))

    def _check_dependencies(self) -> bytes:
        """The dependency check's final answer: the image committed, or why not."""
        refused = self.port.commit()
        if refused is not None:
            nrc, reason = refused
            self.programming_error = bytes((nrc,)) + reason.encode("ascii", "replace")[:200]
            self.negative += 1
            return bytes((NEGATIVE, 0x31, nrc))
        self.programming_error = b"\x00"
        return bytes((0x71, 0x01)) + _be(d.RID_CHECK_DEPENDENCIES, 2) + bytes((d.ROUTINE_OK,))

    # ------------------------------------------------------------------ 0x34, 0x36, 0x37
    def _request_download(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_PROGRAMMING)
        self._need(req, 3, at_least=True)
        alfid = req[2]
        self._need(req, 3 + (alfid >> 4) + (alfid & 0x0F))
        if not self.unlocked:
            raise Refused(NRC_SECURITY_DENIED)
        if req[1] != 0x00 or alfid != d.ADDRESS_AND_LENGTH_FORMAT:
            raise Refused(NRC_OUT_OF_RANGE)  # no compression or encryption; 4-byte fields
        address, size = _u32(req, 3), _u32(req, 7)
        if address != d.MEMORY_ADDRESS or not 0 < size <= self.port.max_download:
            raise Refused(NRC_OUT_OF_RANGE)
        if self.downloading or not self.erased:
            raise Refused(NRC_UPLOAD_DOWNLOAD_NOT_ACCEPTED)  # erase first, one at a time
        self.downloading, self.downloaded = True, False
        self.block_counter = 0
        self.download_size, self.download_offset = size, 0
        return bytes((0x74, d.LENGTH_FORMAT)) + _be(d.MAX_BLOCK_LENGTH, 2)

    def _transfer_data(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_PROGRAMMING)
        self._need(req, 2, at_least=True)
        if not self.downloading:
            raise Refused(NRC_REQUEST_SEQUENCE_ERROR)
        if len(req) > d.MAX_BLOCK_LENGTH:
            raise Refused(NRC_INCORRECT_LENGTH)
        counter, data = req[1], req[2:]
        expected = (self.block_counter + 1) & 0xFF
        if counter != expected:
            if counter == self.block_counter and self.download_offset > 0:
                return bytes((0x76, counter))  # the last block again: its answer was lost
            raise Refused(NRC_WRONG_BLOCK_COUNTER)
        if self.download_offset + len(data) > self.download_size:
            raise Refused(NRC_TRANSFER_SUSPENDED)  # more than the 0x34 announced
        try:
            self.port.write(self.download_offset, bytes(data))
        except ValueError:
            raise Refused(NRC_PROGRAMMING_FAILURE) from None
        self.block_counter = counter
        self.download_offset += len(data)
        return bytes((0x76, counter))

    def _transfer_exit(self, req: bytes) -> bytes | None:
        self._in_session(d.SESSION_PROGRAMMING)
        self._need(req, 1, at_least=True)
        if not self.downloading or self.download_offset != self.download_size:
            raise Refused(NRC_REQUEST_SEQUENCE_ERROR)
        self.downloading, self.downloaded = False, True
        return b"\x77"
