"""``hil diag``, the workshop tool, and the UDS client it shares with ``hil flash``.

UDS (ISO 14229-1) on ISO-TP (ISO 15765-2, 11-bit normal addressing, frames padded to 8 bytes
with 0xCC) on the target's diagnostic CAN ids, which come from the DBC (``BusSpec.diag_ids``).
The protocol's numbers come from ``firmware.common.uds_defs``, the file the ECU's server reads
too, so that the two sides cannot drift apart.

Why our own layer around udsoncan (its ``Client`` over ``PythonIsoTpConnection`` over a
can-isotp ``NotifierBasedCanStack``): every wait it does has to be bounded and every failure
has to come out as one line that names the step and the negative response code, where udsoncan
raises several exception types and logs to the root logger. :class:`UdsLink` does that mapping
in one place (:meth:`UdsLink.step`), and :func:`connect` opens and closes the bus, notifier,
ISO-TP stack and client in one place, on every exit path.

    hil diag --target etb --transport unix --channel hil0 read version crc bank live
    hil diag --target etb --transport unix --channel hil0 read-dtc
    hil diag --target etb --transport unix --channel hil0 clear-dtc

Bad input (unknown target or DID, a transport that cannot open) is a ``RunError``, exit 2,
before anything is sent; an ECU that refuses, does not answer or answers wrongly is a
:class:`UdsFailed`, exit 1.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import can
import isotp
import udsoncan
import udsoncan.configs
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection
from udsoncan.exceptions import (
    InvalidResponseException,
    NegativeResponseException,
    TimeoutException,
    UnexpectedResponseException,
)
from udsoncan.ResponseCode import ResponseCode

from canlayer.dbc import DbcError, MessageSpec
from canlayer.params import fmt_number
from canlayer.transport import TransportError, open_bus, resolve_transport
from firmware.common import uds_defs as uds
from firmware.common.states import STATE_NAMES
from hil.errors import RunError
from hil.run.drivers import SEND_TIMEOUT_S
from hil.targets import Target, TargetError, get_target

# --------------------------------------------------------------------------- timing
#: ISO 14229-2 P2_client = P2_server + delta P2, the network's share: the server answers
#: within P2 of the request's last frame, the tool allows the bus and its own threads this much
#: more (a loaded 2-core host wakes a thread late by a few ms, a GC pause by more).
DELTA_P2_MS = 25
P2_CLIENT_MS = uds.P2_MS + DELTA_P2_MS
P2_STAR_CLIENT_MS = uds.P2_STAR_MS + DELTA_P2_MS
#: default ``--timeout-s``: the longest one request may take to its final answer, response
#: pending (0x78) answers included: two P2* periods
REQUEST_TIMEOUT_S = 2 * uds.P2_STAR_MS / 1000
MAX_TIMEOUT_S = 600.0
#: ``--p2-ms``: the tester's P2_client, for an ECU or a gateway slower than this ECU's P2 (the
#: default, P2_CLIENT_MS); at most P2*, beyond which a server must have sent 0x78
MAX_P2_MS = P2_STAR_CLIENT_MS
#: ISO 15765-2 N_Bs (flow control after a first frame) and N_Cr (between consecutive frames)
N_BS_MS = 1000
N_CR_MS = 1000
NOTIFIER_POLL_S = 0.1  # the notifier thread's recv timeout: how soon it sees a stop

# --------------------------------------------------------------------------- ISO-TP
PADDING_BYTE = 0xCC
CAN_DL = 8  # classic CAN frames, also on a CAN FD run's bus
ISOTP_PARAMS: dict[str, Any] = {
    "tx_padding": PADDING_BYTE,
    "tx_data_length": CAN_DL,
    "tx_data_min_length": CAN_DL,
    "stmin": 0,  # our flow control: the ECU may send its consecutive frames back to back,
    "blocksize": 0,  # and all of them without another flow control
    "rx_flowcontrol_timeout": N_BS_MS,
    "rx_consecutive_frame_timeout": N_CR_MS,
    # the P2 timer starts when the request's last frame is out, not when it is queued
    "blocking_send": True,
    "logger_name": "hil.uds.isotp",
}
LOG_NAME = "hil.uds"
# udsoncan and can-isotp log warnings (every negative response, every ISO-TP timeout); the
# failure reaches the user once, as UdsFailed. A handler here keeps Python's last-resort
# handler from printing them on stderr; an application that configures logging still sees them.
for _name in (f"UdsClient[{LOG_NAME}]", f"Connection[{LOG_NAME}]", ISOTP_PARAMS["logger_name"]):
    logging.getLogger(_name).addHandler(logging.NullHandler())


class UdsFailed(RunError):
    """The ECU refused a step, did not answer in time, or answered wrongly (exit 1).

    ``step`` names the step with its request bytes (``security access (27 02)``), ``reason``
    says what happened, ``nrc`` is the negative response code (None if there was none),
    ``retryable`` is True for a lost answer or a request that could not be sent whole."""

    exit_status = 1

    def __init__(self, tool: str, step: str, reason: str, nrc: int | None = None,
                 retryable: bool = False) -> None:
        super().__init__(f'{tool}: step "{step}": {reason}')
        self.tool, self.step, self.reason, self.nrc, self.retryable = (
            tool, step, reason, nrc, retryable)

    def with_reason(self, reason: str) -> UdsFailed:
        return UdsFailed(self.tool, self.step, reason, self.nrc, self.retryable)


# --------------------------------------------------------------------------- pure decoding
def nrc_name(code: int) -> str:
    """ISO 14229-1's name of a negative response code, ``0x35`` -> ``invalidKey`` (udsoncan's
    table, written as the standard writes it)."""
    name = ResponseCode.get_name(code)
    if not name or name.isdigit():
        return "unknown"
    return (name[0].lower() + name[1:]).replace("_", "-")


def nrc_text(code: int) -> str:
    """``0x35 invalidKey``."""
    return f"0x{code:02X} {nrc_name(code)}"


def decode_ascii(payload: bytes) -> str:
    """An ASCII DID (the version ``"1.2.3"``, the boot source): undecodable bytes shown as
    ``\\xNN``, never an exception (a workshop tool shows what it got)."""
    return bytes(payload).decode("ascii", errors="backslashreplace")


def decode_uint(payload: bytes, size: int) -> int:
    """A big-endian unsigned DID of ``size`` bytes (ISO 14229: big-endian on the wire)."""
    if len(payload) != size:
        raise ValueError(f"{len(payload)} bytes, {size} expected")
    return int.from_bytes(payload, "big")


def decode_i32(payload: bytes) -> int:
    """A big-endian I32 (a live signal's raw value)."""
    if len(payload) != 4:
        raise ValueError(f"{len(payload)} bytes, 4 expected")
    return int.from_bytes(payload, "big", signed=True)


@dataclass(frozen=True)
class FreezeFrame:
    """``DID_FREEZE_FRAME``: when a DTC first occurred and the value that tripped it."""

    first_ms: int
    value: int


FREEZE_FRAME = struct.Struct(">Ii")  # uds_defs.DID_FREEZE_FRAME: U32 ms, I32 freeze value


def decode_freeze_frame(payload: bytes) -> FreezeFrame:
    if len(payload) != FREEZE_FRAME.size:
        raise ValueError(f"{len(payload)} bytes, {FREEZE_FRAME.size} expected")
    first_ms, value = FREEZE_FRAME.unpack(payload)
    return FreezeFrame(first_ms, value)


def decode_programming_error(payload: bytes) -> tuple[int, str]:
    """``DID_PROGRAMMING_ERROR``: the NRC the last refused download got and the ASCII reason
    (``(0, "")``: none)."""
    if not payload:
        return 0, ""
    return payload[0], decode_ascii(payload[1:])


def programming_error_text(value: tuple[int, str]) -> str:
    nrc, reason = value
    if nrc == 0 and not reason:
        return "none"
    return f"{nrc_text(nrc)}: {reason}" if reason else nrc_text(nrc)


BANK_NAMES = {code: bank for bank, code in uds.BANK_CODES.items()}


def bank_text(code: int) -> str:
    """``DID_ACTIVE_BANK``: ``a``, ``b``, or ``none (defaults)``."""
    bank = BANK_NAMES.get(code, f"#{code}")
    return "none (defaults)" if bank is None else str(bank)


def state_text(code: int) -> str:
    return f"{code} ({STATE_NAMES.get(code, 'unknown')})"


def live_text(m: MessageSpec, index: int, raw: int) -> str:
    """A live signal's raw I32 scaled with its DBC signal's scale and unit (``42.5 %``); an
    enum with its label (``1 (RUN)``)."""
    name = m.signal_names[index]
    sig = m.message.get_signal_by_name(name)
    label = m.choices.get(name, {}).get(raw)
    if label is not None:
        return f"{raw} ({label})"
    value: float | int = raw if sig.scale == 1 else raw * sig.scale
    unit = f" {sig.unit}" if sig.unit and sig.unit != "-" else ""
    return f"{fmt_number(value)}{unit}"


def dtc_code(number: int) -> str:
    """ISO 15031-6 / SAE J2012 text of a 3-byte DTC (``0x100300`` -> ``P1003-00``)."""
    return udsoncan.Dtc(number).id_iso()


DTC_STATUS_BITS = ("testFailed", "testFailedThisOperationCycle", "pendingDTC", "confirmedDTC",
                   "testNotCompletedSinceLastClear", "testFailedSinceLastClear",
                   "testNotCompletedThisOperationCycle", "warningIndicatorRequested")


def dtc_status_text(status: int) -> str:
    """``0x09 testFailed confirmedDTC`` (ISO 14229-1 D.2 bit names)."""
    names = [n for i, n in enumerate(DTC_STATUS_BITS) if status & (1 << i)]
    return " ".join([f"0x{status:02X}", *names])


@dataclass(frozen=True)
class DtcReport:
    """One DTC as 0x19 02 and its 0x19 04 snapshot give it (``freeze`` None: no snapshot)."""

    number: int
    status: int
    freeze: FreezeFrame | None = None

    @property
    def bit(self) -> int | None:
        return uds.dtc_bit(self.number)


def format_dtc(r: DtcReport, dtc_info: dict[int, tuple[str, str, str]]) -> list[str]:
    """Two lines of a DTC: code, name, status, first occurrence and freeze value; its reason."""
    unknown = ("unknown", "not a DTC of this ECU", "-")
    name, reason, unit = unknown if r.bit is None else dtc_info.get(r.bit, unknown)
    head = f"{dtc_code(r.number)}  {name}  status {dtc_status_text(r.status)}"
    if r.freeze is None:
        head += "  (no snapshot)"
    else:
        head += f"  first at {r.freeze.first_ms} ms"
        if unit != "-":
            head += f", freeze value {r.freeze.value} {unit}"
    return [head, f"    {reason}"]


# --------------------------------------------------------------------------- DIDs
class _Codec(udsoncan.DidCodec):
    """udsoncan's DID codec hook: cut ``size`` bytes (None: the rest of the response, which is
    why a variable-length DID is read alone) and decode them with ``decode``."""

    def __init__(self, size: int | None, decode: Callable[[bytes], Any]) -> None:
        self.size, self._decode = size, decode

    def decode(self, did_payload: bytes) -> Any:
        return self._decode(bytes(did_payload))

    def __len__(self) -> int:
        if self.size is None:
            raise udsoncan.DidCodec.ReadAllRemainingData
        return self.size


@dataclass(frozen=True)
class DidSpec:
    """A DID the tool reads: its number, the name ``hil diag read`` takes, how many bytes it
    has (None: variable), how to decode them and how to show the value."""

    number: int
    name: str
    size: int | None
    decode: Callable[[bytes], Any]
    show: Callable[[Any], str] = str

    @property
    def codec(self) -> _Codec:
        return _Codec(self.size, self.decode)

    @property
    def label(self) -> str:
        """The step's name in an error line: ``read version (22 F189)``."""
        return f"read {self.name} (22 {self.number:04X})"


def _u(size: int) -> Callable[[bytes], int]:
    return lambda payload: decode_uint(payload, size)


#: the identification and boot DIDs, by the name ``hil diag read`` takes (uds_defs has them)
FIXED_DIDS: tuple[DidSpec, ...] = (
    DidSpec(uds.DID_SOFTWARE_VERSION, "version", None, decode_ascii),
    DidSpec(uds.DID_IMAGE_CRC, "crc", 4, _u(4), lambda v: f"0x{v:08x}"),
    DidSpec(uds.DID_ACTIVE_BANK, "bank", 1, _u(1), bank_text),
    DidSpec(uds.DID_BOOT_COUNT, "boots", 4, _u(4)),
    DidSpec(uds.DID_BOOT_SOURCE, "boot-source", None, decode_ascii),
    DidSpec(uds.DID_PROGRAMMING_ERROR, "programming-error", None, decode_programming_error,
            programming_error_text),
    DidSpec(uds.DID_ECU_STATE, "state", 1, _u(1), state_text),
)
FIXED_BY_NUMBER = {d.number: d for d in FIXED_DIDS}
FIXED_BY_NAME = {d.name: d for d in FIXED_DIDS}
LIVE_WORD = "live"


def live_dids(target: Target) -> list[DidSpec]:
    """``DID_LIVE_BASE + i`` for the i-th of ``BusSpec.live_signals``, named ``MSG.Signal``."""
    spec = target.bus_spec()
    out = []
    for i, (m, index) in enumerate(spec.live_signals(target.ecu.node)):
        out.append(DidSpec(uds.DID_LIVE_BASE + i, f"{m.name}.{m.signal_names[index]}", 4,
                           decode_i32, lambda raw, m=m, index=index: live_text(m, index, raw)))
    return out


def raw_did(number: int) -> DidSpec:
    """A DID the tool has no decoding for: its bytes in hex."""
    return DidSpec(number, f"0x{number:04X}", None, bytes, lambda b: b.hex(" ") or "(empty)")


def resolve_dids(words: Sequence[str], target: Target) -> list[DidSpec]:
    """``hil diag read`` arguments to DIDs: names (``version``), ``live`` (every live signal),
    live signal names (``ETB_STATUS.PositionPct``, any case) and numbers (``0xF189``, ``61833``;
    one we have no decoding for is shown in hex). RunError for anything else."""
    live = live_dids(target)
    live_by_name = {d.name.lower(): d for d in live}
    by_number = {**FIXED_BY_NUMBER, **{d.number: d for d in live}}
    out: list[DidSpec] = []
    for word in words:
        w = word.strip()
        if w.lower() == LIVE_WORD:
            out += live
        elif w.lower() in FIXED_BY_NAME:
            out.append(FIXED_BY_NAME[w.lower()])
        elif w.lower() in live_by_name:
            out.append(live_by_name[w.lower()])
        else:
            try:
                number = int(w, 0)
            except ValueError:
                number = -1
            if not 0 <= number <= 0xFFFF:
                names = ", ".join(FIXED_BY_NAME)
                example = f", {live[0].name}" if live else ""
                raise RunError(f"unknown DID {word!r}: a number (0xF189) or one of {names}, "
                               f"{LIVE_WORD} (every live signal) or a live signal{example}")
            out.append(by_number.get(number) or raw_did(number))
    return out


@dataclass(frozen=True)
class DidValue:
    """A DID as read: what it is, its decoded value, and the text ``hil diag`` prints."""

    spec: DidSpec
    value: Any

    @property
    def text(self) -> str:
        return self.spec.show(self.value)


FREEZE_CODEC = _Codec(FREEZE_FRAME.size, decode_freeze_frame)

# --------------------------------------------------------------------------- the link


class _Stack(isotp.NotifierBasedCanStack):
    """can-isotp's stack with a bounded send: its own transmit function sends with no timeout,
    so a bus member that stops reading (unixcan pushes back) would hang the stack's thread.
    Here a frame the bus does not take within ``SEND_TIMEOUT_S`` is a bus failure, recorded in
    ``tx_error``; later frames are dropped at once, and the step that waits for the answer
    reports the bus failure instead of a missing answer."""

    def __init__(self, bus: can.BusABC, notifier: can.Notifier, **kwargs: Any) -> None:
        super().__init__(bus, notifier, **kwargs)
        self.tx_error: str | None = None
        self.last_error: isotp.IsoTpError | None = None
        self.txfn = self._send_bounded  # replaces can-isotp's unbounded python-can send

    def _send_bounded(self, msg: isotp.CanMessage) -> None:
        if self.tx_error is not None:
            return
        frame = can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                            is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                            bitrate_switch=msg.bitrate_switch)
        try:
            self.bus.send(frame, timeout=SEND_TIMEOUT_S)
        except can.CanError as exc:
            self.tx_error = " ".join(str(exc).split()) or type(exc).__name__

    def on_error(self, error: isotp.IsoTpError) -> None:
        self.last_error = error


class _Connection(PythonIsoTpConnection):
    """udsoncan's connection with a bound on sending a request: udsoncan's client sends
    without a timeout, and a blocking ISO-TP send of a long request would wait for flow
    control frames for as long as the ECU keeps sending wait frames."""

    def __init__(self, layer: _Stack, send_timeout_s: float) -> None:
        super().__init__(layer, name=LOG_NAME)
        self.send_timeout_s = send_timeout_s

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        super().specific_send(payload, self.send_timeout_s if timeout is None else timeout)


class UdsLink:
    """An open UDS channel to one ECU: the udsoncan ``client``, and :meth:`step`, which turns
    every way a request can fail into one :class:`UdsFailed` naming the step."""

    def __init__(self, client: Client, target: Target, tool: str, timeout_s: float,
                 stack: _Stack | None = None, p2_ms: int = P2_CLIENT_MS) -> None:
        self.client, self.target, self.tool, self.timeout_s = client, target, tool, timeout_s
        self.stack, self.p2_ms = stack, p2_ms
        self.label = ""
        self.pending_seen = False
        client.set_config("nrc78_callback", self._on_pending)

    def _on_pending(self) -> None:  # udsoncan: a 0x78 came, it now waits P2*
        self.pending_seen = True

    def fail(self, reason: str, nrc: int | None = None, retryable: bool = False) -> UdsFailed:
        return UdsFailed(self.tool, self.label, reason, nrc, retryable)

    def _timeout_reason(self, elapsed_s: float) -> str:
        if self.stack is not None and self.stack.tx_error is not None:
            return f"cannot send on the bus: {self.stack.tx_error}"
        if elapsed_s >= self.timeout_s * 0.999:
            return f"no final response within {self.timeout_s:g} s (--timeout-s)"
        if self.pending_seen:
            return (f"no final response within {P2_STAR_CLIENT_MS} ms of the last response "
                    "pending (0x78)")
        if self.p2_ms != P2_CLIENT_MS:
            return f"no response within {self.p2_ms} ms (--p2-ms)"
        return (f"no response within {P2_CLIENT_MS} ms (P2 {uds.P2_MS} ms + {DELTA_P2_MS} ms "
                "for the bus)")

    def _send_failure(self, exc: Exception) -> str:
        stack = self.stack
        if stack is not None and stack.tx_error is not None:
            return f"cannot send on the bus: {stack.tx_error}"
        if isinstance(exc, isotp.BlockingSendTimeout):
            return f"the request was not sent within {self.timeout_s:g} s (ISO-TP)"
        err = stack.last_error if stack is not None else None
        if isinstance(err, isotp.FlowControlTimeoutError):
            return f"no ISO-TP flow control from the ECU within {N_BS_MS} ms (N_Bs)"
        return f"ISO-TP send failed ({type(err).__name__ if err else 'no detail'})"

    @contextlib.contextmanager
    def step(self, label: str) -> Iterator[None]:
        """Run one step; any failure leaves as :class:`UdsFailed` with ``label`` (or the label
        the step changed it to, e.g. from ``27 01`` to ``27 02`` in security access)."""
        self.label, self.pending_seen = label, False
        if self.stack is not None:
            self.stack.last_error = None
        t0 = time.monotonic()
        try:
            yield
        except NegativeResponseException as exc:
            code = int(exc.response.code)
            raise self.fail(f"negative response {nrc_text(code)}", nrc=code) from None
        except TimeoutException:
            reason = self._timeout_reason(time.monotonic() - t0)
            bus_failed = self.stack is not None and self.stack.tx_error is not None
            raise self.fail(reason, retryable=not bus_failed) from None
        except isotp.BlockingSendFailure as exc:
            # a repeat is worth it when the ISO-TP stack gave up on the request (no flow
            # control): it is idle again. Not when the bus failed, nor after our own bound
            # (BlockingSendTimeout), when the request may still be on its way
            bus_failed = self.stack is not None and self.stack.tx_error is not None
            retryable = not bus_failed and not isinstance(exc, isotp.BlockingSendTimeout)
            raise self.fail(self._send_failure(exc), retryable=retryable) from None
        except (InvalidResponseException, UnexpectedResponseException) as exc:
            what = "invalid" if isinstance(exc, InvalidResponseException) else "unexpected"
            payload = bytes(exc.response.original_payload or b"")
            shown = payload[:16].hex(" ").upper() + (" ..." if len(payload) > 16 else "")
            detail = " ".join(str(exc).split(". ")[0].split())
            raise self.fail(f"{what} response {shown or '(empty)'}: {detail}") from None

    def drop_late_answers(self, n: int, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` each for at most ``n`` answers still due to requests sent
        again (their first answers came late), and drop them; returns how many came."""
        got = 0
        for _ in range(n):
            if self.client.conn.wait_frame(timeout=timeout_s, exception=False) is None:
                break
            got += 1
        return got

    def read(self, spec: DidSpec, label: str | None = None) -> DidValue:
        """ReadDataByIdentifier (0x22) of one DID, decoded."""
        self.client.config["data_identifiers"][spec.number] = spec.codec
        with self.step(label or spec.label):
            r = self.client.read_data_by_identifier(spec.number)
            assert r is not None
            try:
                value = r.service_data.values[spec.number]
            except KeyError:
                raise self.fail(f"the response lacks DID 0x{spec.number:04X}") from None
        return DidValue(spec, value)

    def read_dtcs(self) -> list[DtcReport]:
        """ReadDTCInformation: every DTC whose status matches the availability mask (0x19 02),
        then each one's freeze record (0x19 04 ... 01)."""
        mask = uds.DTC_STATUS_AVAILABILITY
        with self.step(f"read DTCs (19 02 {mask:02X})"):
            r = self.client.get_dtc_by_status_mask(mask)
            assert r is not None
            found = [(int(d.id), d.status.get_byte_as_int()) for d in r.service_data.dtcs]
        out = []
        for number, status in found:
            rec = uds.DTC_SNAPSHOT_RECORD
            with self.step(f"read DTC snapshot (19 04 {number:06X} {rec:02X})"):
                s = self.client.get_dtc_snapshot_by_dtc_number(number, record_number=rec)
                assert s is not None
                frames = [snap.data for d in s.service_data.dtcs for snap in d.snapshots
                          if getattr(snap, "did", None) == uds.DID_FREEZE_FRAME]
            out.append(DtcReport(number, status, frames[0] if frames else None))
        return out

    def clear_dtcs(self) -> None:
        """ClearDiagnosticInformation of every group (0x14 FFFFFF)."""
        with self.step(f"clear DTCs (14 {uds.DTC_GROUP_ALL:06X})"):
            self.client.clear_dtc(uds.DTC_GROUP_ALL)


def client_config(target: Target, timeout_s: float, p2_ms: int = P2_CLIENT_MS
                  ) -> dict[str, Any]:
    """udsoncan's configuration: the timing of uds_defs (the ECU's numbers, not what its session
    response says: one source; ``p2_ms`` the tester's P2 instead of the default), ISO
    14229-1:2013 responses (a session response carries the server's P2 and P2*), and the DID
    codecs."""
    dids: dict[int, Any] = {d.number: d.codec for d in (*FIXED_DIDS, *live_dids(target))}
    dids[uds.DID_FREEZE_FRAME] = FREEZE_CODEC
    return {
        **udsoncan.configs.default_client_config,
        "request_timeout": timeout_s,
        "p2_timeout": p2_ms / 1000,
        "p2_star_timeout": P2_STAR_CLIENT_MS / 1000,
        "use_server_timing": False,
        "standard_version": 2013,
        "data_identifiers": dids,
        "dtc_snapshot_did_size": 2,
        "logger_name": LOG_NAME,
    }


def check_timeout(timeout_s: float) -> float:
    if not (math.isfinite(timeout_s) and 0 < timeout_s <= MAX_TIMEOUT_S):
        raise RunError(f"bad --timeout-s {timeout_s!r}: seconds > 0 and at most "
                       f"{MAX_TIMEOUT_S:g} expected")
    return timeout_s


def check_p2(p2_ms: int) -> int:
    if isinstance(p2_ms, bool) or not isinstance(p2_ms, int) or not 1 <= p2_ms <= MAX_P2_MS:
        raise RunError(f"bad --p2-ms {p2_ms!r}: whole milliseconds from 1 to {MAX_P2_MS} (P2*) "
                       "expected")
    return p2_ms


def tool_target(name: str | Target) -> Target:
    if isinstance(name, Target):
        return name
    try:
        return get_target(name)
    except TargetError as exc:
        raise RunError(str(exc)) from None


def resolve_bus(transport: str, channel: str | None) -> tuple[str, str]:
    """``(interface, channel)`` of a running ECU's bus. Unlike ``hil run`` the tool joins a bus
    and never makes one up, so ``unix`` and ``virtual`` need ``--channel``."""
    try:
        choice = resolve_transport(transport, channel)
    except TransportError as exc:
        raise RunError(str(exc)) from None
    if choice.note:
        print(f"note: {choice.note}", file=sys.stderr)
    if choice.channel is None:
        raise RunError(f"--transport {transport} ({choice.interface}) needs --channel: the "
                       "channel of the running ECU (`hil run` prints it: \"bus: unixcan channel "
                       "hil-4242 ...\")")
    return choice.interface, choice.channel


@contextlib.contextmanager
def connect(target: str | Target, transport: str = "auto", channel: str | None = None, *,
            timeout_s: float = REQUEST_TIMEOUT_S, tool: str = "hil diag",
            bus: can.BusABC | None = None, notifier: can.Notifier | None = None,
            p2_ms: int = P2_CLIENT_MS) -> Iterator[UdsLink]:
    """An open :class:`UdsLink` to ``target``'s ECU, closed on every exit path (error or
    Ctrl-C): the client and its ISO-TP stack, the notifier, the bus, in that order.

    The bus is opened as ``hil run`` opens it (``resolve_transport``, ``open_bus``), with an
    acceptance filter for the ECU's physical response id. ``bus`` (and ``notifier``, if the bus
    has one already: python-can allows one per bus) instead: a bus of the caller's, which stays
    open (in-process tests on ``virtual``)."""
    t = tool_target(target)
    check_timeout(timeout_s)
    check_p2(p2_ms)
    try:
        req_id, resp_id, _func_id = t.bus_spec().diag_ids(t.ecu.node)
    except DbcError as exc:
        raise RunError(f"target {t.name}: {exc}") from None
    with contextlib.ExitStack() as stack:
        if bus is None:
            interface, chan = resolve_bus(transport, channel)
            if interface == "unixcan":
                from canlayer.transport.unixcan import live_members

                if not live_members(chan):
                    raise UdsFailed(tool, "open the bus",
                                    f"unixcan channel {chan!r} has no member: no ECU runs there "
                                    f"(`hil run {t.name} --transport unix --channel {chan}`)")
            filters = [{"can_id": resp_id, "can_mask": 0x7FF, "extended": False}]
            try:
                bus = open_bus(interface, chan, can_filters=filters)
            except TransportError as exc:
                raise RunError(str(exc)) from None
            stack.callback(bus.shutdown)
        if notifier is None:
            notifier = can.Notifier(bus, [], timeout=NOTIFIER_POLL_S)
            stack.callback(notifier.stop)
        address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=req_id, rxid=resp_id)
        layer = _Stack(bus, notifier, address=address, params=ISOTP_PARAMS)
        layer.error_handler = layer.on_error
        client = Client(_Connection(layer, timeout_s),
                        config=client_config(t, timeout_s, p2_ms))
        client.open()
        stack.callback(client.close)
        yield UdsLink(client, t, tool, timeout_s, layer, p2_ms)


# --------------------------------------------------------------------------- the API
def read_dids(target: str | Target, dids: Sequence[int | str], transport: str = "auto",
              channel: str | None = None, *, timeout_s: float = REQUEST_TIMEOUT_S,
              bus: can.BusABC | None = None) -> list[DidValue]:
    """Read DIDs (numbers or ``hil diag read`` names) one request each, in order."""
    t = tool_target(target)
    specs = resolve_dids([str(d) for d in dids], t)
    with connect(t, transport, channel, timeout_s=timeout_s, bus=bus) as link:
        return [link.read(s) for s in specs]


def read_did(target: str | Target, did: int | str, transport: str = "auto",
             channel: str | None = None, *, timeout_s: float = REQUEST_TIMEOUT_S,
             bus: can.BusABC | None = None) -> Any:
    """One DID's decoded value (``read_did("etb", "version", "unix", "hil0")`` -> ``"1.2.3"``;
    ``live`` is several DIDs: use :func:`read_dids`)."""
    values = read_dids(target, [did], transport, channel, timeout_s=timeout_s, bus=bus)
    if len(values) != 1:
        raise RunError(f"{did!r} names {len(values)} DIDs: read_dids reads several")
    return values[0].value


def read_dtcs(target: str | Target, transport: str = "auto", channel: str | None = None, *,
              timeout_s: float = REQUEST_TIMEOUT_S, bus: can.BusABC | None = None
              ) -> list[DtcReport]:
    with connect(target, transport, channel, timeout_s=timeout_s, bus=bus) as link:
        return link.read_dtcs()


def clear_dtcs(target: str | Target, transport: str = "auto", channel: str | None = None, *,
               timeout_s: float = REQUEST_TIMEOUT_S, bus: can.BusABC | None = None) -> None:
    with connect(target, transport, channel, timeout_s=timeout_s, bus=bus) as link:
        link.clear_dtcs()


def cmd_diag(args: Any) -> int:
    """``hil diag``: what each subcommand read, on stdout."""
    t = tool_target(args.target)
    check_timeout(args.timeout_s)
    check_p2(args.p2_ms)
    specs = resolve_dids(args.dids, t) if args.diag_cmd == "read" else []
    with connect(t, args.transport, args.channel, timeout_s=args.timeout_s,
                 p2_ms=args.p2_ms) as link:
        if args.diag_cmd == "read":
            for s in specs:
                v = link.read(s)
                print(f"{s.name} = {v.text}", flush=True)
        elif args.diag_cmd == "read-dtc":
            reports = link.read_dtcs()
            print(f"{t.name}: {len(reports)} DTC{'' if len(reports) == 1 else 's'}")
            for r in reports:
                print("\n".join(f"  {line}" for line in format_dtc(r, dict(t.ecu.dtc_info))))
        else:
            link.clear_dtcs()
            print(f"{t.name}: DTCs cleared")
    return 0
