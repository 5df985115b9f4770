"""DBC files into a :class:`BusSpec`: the single source of truth for frames (offline code).

A bus is described by one or more DBC files: a target's own (``dbc/etb.dbc``) and the bench's
(``dbc/bench.dbc``, the lockstep ``BENCH_SYNC``). cantools parses them once; this module checks
what the bench relies on and builds, per message, a :class:`MessageSpec` with the integer
runtime objects the tick uses (:class:`~canlayer.codec.FrameLayout`,
:class:`~canlayer.e2e.E2eLayout`).

Conventions read from the DBC (each refused with one :class:`DbcError` line if violated):

* ``GenMsgCycleTime`` (ms, message attribute): cyclic messages; a whole number of base ticks.
* ``E2E_DataId`` (message attribute, 16 bits): the message is E2E-protected (AUTOSAR profile
  5, ``canlayer.e2e``); its fields are the signals whose ``E2E_Role`` attribute is ``Crc`` and
  ``Counter`` (typed, never found by position), and they must be the profile-5 header: the CRC
  unsigned at ``0|16``, the counter unsigned at ``16|8``. Data ids are unique on a bus.
* ``HilTickEnd`` (message attribute, 1): the last frame its sender transmits in each tick; in
  lockstep the receiving side waits for it (the plant for the ECU's actuation, the ECU for the
  bench's sync). At most one per sender.
* ``DiagRole`` (message enum attribute ``PhysReq``, ``PhysResp``, ``FuncReq``): a UDS channel
  (ISO-TP frames, event-driven, no E2E): an ECU's physical request and response ids and the
  bus's functional request id (``BusSpec.diag_ids``). They are not COM messages: the per-node
  sets below leave them out.
* ``SecOC`` (message attribute, 1): an E2E-protected message that is authenticated when the
  bus runs SecOC (``canlayer.secoc``; the calibration's ``secoc``): :meth:`BusSpec.secured`
  turns it into its secured frame, 16 bytes of CAN FD (the authentic PDU padded to 8 bytes,
  the 32-bit freshness value, the truncated MAC), keyed per ECU (the DBC file's name:
  ``etb``, ``winch``, ``bench``). The run's ``bus.dbc`` then describes the secured frames,
  ``SecOcFreshness`` and ``SecOcMac`` included, so cantools decodes their logs.
* Senders (``BO_ ... NODE``) and signal receivers give each node's TX and RX sets.
* Value tables (``VAL_``) name enum values, e.g. ``EcuState``.
* Every scale is a power of two with offset 0, so raw values are the firmware's Q values.

Reads are bounded: a DBC must be a regular file of at most ``DBC_MAX_BYTES``.
"""

from __future__ import annotations

import copy
import logging
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Signal
from cantools.database.can.formats.dbc import dbc_writer
from cantools.database.conversion import IdentityConversion

from canlayer.codec import FrameLayout, SignalField
from canlayer.e2e import COUNTER_BYTE, DATA_ID_MAX, E2eLayout, protect
from canlayer.secoc import (
    FV_BYTE,
    FV_BYTES,
    MAC_BYTE,
    MAC_BYTES,
    SECURED_LENGTH,
    MacKey,
    SecOcLayout,
    derive_key,
    secure,
)
from canlayer.timebase import TICK_US

DBC_DIR_DEFAULT = Path(__file__).resolve().parents[1] / "dbc"
DBC_DIR_ENV = "HIL_DBC_DIR"
BENCH_DBC = "bench.dbc"
DBC_MAX_BYTES = 1 << 20

ROLE_ATTR = "E2E_Role"
ROLE_CRC = "Crc"
ROLE_COUNTER = "Counter"
DATA_ID_ATTR = "E2E_DataId"
TICK_END_ATTR = "HilTickEnd"
DIAG_ATTR = "DiagRole"
SECOC_ATTR = "SecOC"
SECOC_FV_SIGNAL, SECOC_MAC_SIGNAL = "SecOcFreshness", "SecOcMac"
DIAG_PHYS_REQ, DIAG_PHYS_RESP, DIAG_FUNC_REQ = "PhysReq", "PhysResp", "FuncReq"
SYNC_TICK_SIGNAL = "SyncTickHigh"  # BENCH_SYNC: the tick's bits above the E2E counter


class DbcError(Exception):
    """The DBC is missing, unparsable, or breaks a convention of the bench (one line)."""


def dbc_dir() -> Path:
    """``$HIL_DBC_DIR`` if set, else ``<repo>/dbc`` (read at call time, so tests can redirect)."""
    directory = os.environ.get(DBC_DIR_ENV)
    return Path(directory) if directory else DBC_DIR_DEFAULT


def dbc_path(name: str | os.PathLike[str]) -> Path:
    """Path of the DBC file ``name`` (e.g. ``etb.dbc``) in :func:`dbc_dir`; an absolute path
    (a target defined outside the repository) is taken as it is."""
    p = Path(name)
    return p if p.is_absolute() else dbc_dir() / p


def load_database(path: str | os.PathLike[str]) -> Database:
    """Parse one DBC file with cantools; every failure becomes one :class:`DbcError` line."""
    p = Path(path)
    hint = f" (set {DBC_DIR_ENV} to the directory of {p.name})"
    try:
        st = p.stat()
    except OSError:
        raise DbcError(f"DBC file not found: {p}{hint}") from None
    if not p.is_file():
        raise DbcError(f"DBC {p} is not a regular file")
    if st.st_size > DBC_MAX_BYTES:
        raise DbcError(f"DBC {p} is {st.st_size} bytes, more than the {DBC_MAX_BYTES} allowed")
    warnings = _CantoolsWarnings()
    try:
        with warnings:
            db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types for a bad file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise DbcError(f"cannot parse DBC {p}: {first}") from None
    if not isinstance(db, Database):
        raise DbcError(f"cannot parse DBC {p}: not a CAN database")
    _check_unique(db, p)
    if warnings.messages:  # e.g. a message overwritten in cantools' id table: never silent
        raise DbcError(f"DBC {p}: {warnings.messages[0]}")
    return db


class _CantoolsWarnings(logging.Handler):
    """What cantools logs while it parses (it warns, then goes on, where we must refuse)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []
        self._logger = logging.getLogger("cantools")

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())

    def __enter__(self) -> None:
        self._propagate = self._logger.propagate
        self._logger.addHandler(self)
        self._logger.propagate = False  # nothing reaches the user's stderr

    def __exit__(self, *exc: object) -> None:
        self._logger.removeHandler(self)
        self._logger.propagate = self._propagate


def _check_unique(db: Database, path: Path) -> None:
    """Two messages of one file on one id (or with one name) are refused by name."""
    seen_id: dict[int, str] = {}
    seen_name: set[str] = set()
    for m in db.messages:
        if m.frame_id in seen_id:
            raise DbcError(f"DBC {path}: message id 0x{m.frame_id:X} twice: "
                           f"{seen_id[m.frame_id]} and {m.name}")
        if m.name in seen_name:
            raise DbcError(f"DBC {path}: message name {m.name} twice")
        seen_id[m.frame_id] = m.name
        seen_name.add(m.name)


def _attr(obj: Message | Signal, name: str) -> int | None:
    """Integer value of a ``BA_`` attribute of a message or signal (None if not set)."""
    dbc = obj.dbc
    if dbc is None or name not in dbc.attributes:
        return None
    return int(dbc.attributes[name].value)


def _role(db: Database, obj: Signal | Message, attr: str = ROLE_ATTR) -> str | None:
    """The label of an enum attribute (``E2E_Role`` of a signal: ``Crc``, ``Counter``;
    ``DiagRole`` of a message), None if unset or ``None``."""
    value = _attr(obj, attr)
    if value is None:
        return None
    definition = db.dbc.attribute_definitions.get(attr) if db.dbc else None
    choices = list(definition.choices or []) if definition is not None else []
    label = choices[value] if 0 <= value < len(choices) else None
    return None if label in (None, "None") else label


def _raw_limit(signal: Signal, value: float | None, default: int) -> int:
    if value is None:
        return default
    return round(value / signal.scale)


@dataclass(frozen=True)
class MessageSpec:
    """One message of the bus, with the runtime objects built from it.

    ``layout`` packs/unpacks raw values; ``e2e`` is None for an unprotected message;
    ``cycle_ticks`` is None for an event message; ``crc_index``/``counter_index`` are positions
    in the value tuples; ``choices`` maps signal name to its value table. ``secoc_capable``:
    the DBC marks it ``SecOC``; ``secoc`` is set on the secured bus (:meth:`BusSpec.secured`),
    where ``length`` is the secured frame's and ``layout`` stays the authentic PDU's.
    """

    name: str
    frame_id: int
    length: int
    senders: tuple[str, ...]
    receivers: frozenset[str]
    cycle_ms: int | None
    cycle_ticks: int | None
    e2e: E2eLayout | None
    crc_index: int | None
    counter_index: int | None
    tick_end: bool
    layout: FrameLayout
    message: Message
    source: str
    choices: dict[str, dict[int, str]]
    diag_role: str | None = None  # PhysReq, PhysResp, FuncReq: a UDS channel, not COM
    secoc_capable: bool = False
    secoc: SecOcLayout | None = None

    @property
    def signal_names(self) -> tuple[str, ...]:
        return self.layout.names

    @property
    def payload_indices(self) -> tuple[int, ...]:
        """Positions of the signals other than the E2E fields."""
        return tuple(i for i in range(len(self.layout.names))
                     if i not in (self.crc_index, self.counter_index))

    def encode(self, values: Sequence[int], counter: int | None = None,
               fv: int | None = None) -> bytearray:
        """Pack ``values`` (signal order; E2E positions may hold anything) and protect them
        with ``counter`` if the message is E2E-protected, and secure them with the freshness
        value ``fv`` if it is authenticated (offline helper: tests, tools)."""
        vals = list(values)
        if self.e2e is not None:
            vals[self.crc_index] = 0  # type: ignore[index]
            vals[self.counter_index] = 0  # type: ignore[index]
        data = self.layout.pack(vals)
        if self.e2e is not None:
            if counter is None:
                raise ValueError(f"{self.name} is E2E-protected: give a counter")
            protect(data, counter, self.e2e)
        if self.secoc is not None:
            if fv is None:
                raise ValueError(f"{self.name} is authenticated (SecOC): give a freshness value")
            return secure(data, fv, self.secoc)
        return data

    def decode(self, data: bytes | bytearray) -> dict[str, int]:
        """The authentic PDU's raw values (a secured frame's freshness value and MAC left out)."""
        return self.layout.unpack_dict(data[:self.layout.length])


def _message_spec(db: Database, m: Message, source: str) -> MessageSpec:
    if m.is_multiplexed():
        raise DbcError(f"{m.name}: multiplexed messages are not supported")
    if m.is_extended_frame:
        raise DbcError(f"{m.name}: extended (29-bit) ids are not used on this bench")
    fields = []
    roles: dict[str, int] = {}
    diag = _role(db, m, DIAG_ATTR)
    if diag is not None and (_attr(m, DATA_ID_ATTR) or m.cycle_time or m.length != 8):
        raise DbcError(f"{m.name}: a {DIAG_ATTR} message carries ISO-TP frames: 8 bytes, no "
                       f"{DATA_ID_ATTR}, no GenMsgCycleTime")
    for i, s in enumerate(m.signals if diag is None else ()):  # ISO-TP bytes: no COM fields
        if s.byte_order != "little_endian":
            raise DbcError(f"{m.name}.{s.name}: big-endian signals are not supported")
        if s.is_float:
            raise DbcError(f"{m.name}.{s.name}: float signals are not supported")
        q = -math.log2(s.scale) if s.scale > 0 else math.nan
        if s.offset != 0 or not (q == int(q)):
            raise DbcError(f"{m.name}.{s.name}: scale {s.scale} offset {s.offset}: only power-of-"
                           "two scales with offset 0 keep raw values equal to firmware Q values")
        lo_w = -(1 << (s.length - 1)) if s.is_signed else 0
        hi_w = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        lo_raw = max(lo_w, _raw_limit(s, s.minimum, lo_w))
        hi_raw = min(hi_w, _raw_limit(s, s.maximum, hi_w))
        fields.append(SignalField(s.name, s.start, s.length, s.is_signed, lo_raw, hi_raw))
        role = _role(db, s)
        if role is not None:
            if role in roles:
                raise DbcError(f"{m.name}: two signals with {ROLE_ATTR} {role}")
            roles[role] = i
    data_id = _attr(m, DATA_ID_ATTR)
    e2e = None
    crc_index = roles.get(ROLE_CRC)
    counter_index = roles.get(ROLE_COUNTER)
    if data_id is not None and data_id != 0:
        if crc_index is None or counter_index is None:
            raise DbcError(f"{m.name}: has {DATA_ID_ATTR} but no signals typed {ROLE_ATTR} "
                           f"{ROLE_CRC} and {ROLE_COUNTER}")
        crc, ctr = fields[crc_index], fields[counter_index]
        if ((crc.shift, crc.bits, crc.signed) != (0, 16, False)
                or (ctr.shift, ctr.bits, ctr.signed) != (16, 8, False)):
            raise DbcError(f"{m.name}: E2E layout (CRC {crc.bits} bits at {crc.shift}, counter "
                           f"{ctr.bits} bits at {ctr.shift}) is not implemented: use E2E "
                           "profile 5's header, an unsigned 16-bit CRC at bit 0 and an unsigned "
                           "8-bit counter at bit 16")
        if not 0 < data_id <= DATA_ID_MAX:
            raise DbcError(f"{m.name}: {DATA_ID_ATTR} {data_id} does not fit 16 bits")
        e2e = E2eLayout(data_id)
    elif roles:
        raise DbcError(f"{m.name}: signals typed {ROLE_ATTR} but no {DATA_ID_ATTR}")
    secoc_capable = bool(_attr(m, SECOC_ATTR))
    if secoc_capable and e2e is None:
        raise DbcError(f"{m.name}: {SECOC_ATTR} needs an E2E-protected message (its data id "
                       "is the MAC's)")
    cycle = m.cycle_time or None
    cycle_ticks = None
    if cycle is not None:
        if (cycle * 1000) % TICK_US:
            raise DbcError(f"{m.name}: cycle time {cycle} ms is not a whole number of "
                           f"{TICK_US} us ticks")
        cycle_ticks = cycle * 1000 // TICK_US
    if m.length > 8:
        raise DbcError(f"{m.name}: {m.length}-byte frames are not declared in a DBC here: the "
                       "only longer ones are SecOC's secured frames, which the bench builds from "
                       f"a {SECOC_ATTR} message of up to 8 bytes")
    receivers = frozenset(r for s in m.signals for r in s.receivers)
    choices = {s.name: {int(k): str(v) for k, v in s.choices.items()}
               for s in m.signals if s.choices}
    return MessageSpec(
        name=m.name, frame_id=m.frame_id, length=m.length, senders=tuple(m.senders),
        receivers=receivers, cycle_ms=cycle, cycle_ticks=cycle_ticks, e2e=e2e,
        crc_index=crc_index, counter_index=counter_index,
        tick_end=bool(_attr(m, TICK_END_ATTR)), layout=FrameLayout(m.frame_id, m.name, m.length,
                                                                 tuple(fields)),
        message=m, source=source, choices=choices, diag_role=diag, secoc_capable=secoc_capable,
    )


def _secured_message(m: Message) -> Message:
    """The cantools message of ``m``'s secured frame (for ``bus.dbc``): CAN FD, 16 bytes, its
    signals and the freshness value and MAC after the padded authentic PDU."""
    receivers = sorted({r for s in m.signals for r in s.receivers})
    extra = [Signal(SECOC_FV_SIGNAL, FV_BYTE * 8, FV_BYTES * 8, receivers=receivers,
                    conversion=IdentityConversion(is_float=False), minimum=0,
                    maximum=(1 << (FV_BYTES * 8)) - 1,
                    comment="SecOC freshness value (32-bit message counter, sent whole)"),
             Signal(SECOC_MAC_SIGNAL, MAC_BYTE * 8, MAC_BYTES * 8, receivers=receivers,
                    conversion=IdentityConversion(is_float=False), minimum=0,
                    maximum=(1 << (MAC_BYTES * 8)) - 1,
                    comment="SecOC truncated MAC (HMAC-SHA256, first 32 bits)")]
    return Message(m.frame_id, m.name, SECURED_LENGTH, [*m.signals, *extra],
                   comment=m.comment, senders=list(m.senders), cycle_time=m.cycle_time,
                   dbc_specifics=m.dbc, is_fd=True, strict=True)



class SyncTick:
    """The tick a lockstep sync (``BENCH_SYNC``) names: its E2E counter is the tick's low byte,
    ``SyncTickHigh`` the bits above it, so the sync carries ``tick mod 2**(8 + bits)``.

    Why: the counter alone repeats every 256 ticks, and a header-only frame has nothing else
    that changes, so a sync replayed from 255 ticks earlier is bit for bit the next one; a
    receiver that checks the named tick against its own refuses any replay younger than
    65.536 s (8 more bits), whatever its counter.
    """

    def __init__(self, m: MessageSpec) -> None:
        if m.e2e is None or m.counter_index is None:
            raise DbcError(f"{m.name}: the lockstep trigger must be E2E-protected")
        try:
            self.high_index = m.layout.index(SYNC_TICK_SIGNAL)
        except KeyError:
            raise DbcError(f"{m.name}: the lockstep trigger needs a {SYNC_TICK_SIGNAL} signal "
                           "(the tick's bits above the counter)") from None
        f = m.layout.fields[self.high_index]
        if f.signed:
            raise DbcError(f"{m.name}.{SYNC_TICK_SIGNAL}: must be unsigned")
        self.counter_index = m.counter_index
        self.n_values = len(m.layout.names)
        self.high_bits = f.bits
        self.high_shift = f.shift
        self.mask = (1 << (8 + f.bits)) - 1

    def values(self, tick: int) -> list[int]:
        """Raw values of the sync of ``tick`` (the CRC slot is filled when it is protected)."""
        v = [0] * self.n_values
        v[self.counter_index] = tick & 0xFF
        v[self.high_index] = (tick >> 8) & ((1 << self.high_bits) - 1)
        return v

    def named(self, data: bytes | bytearray) -> int:
        """The tick (modulo ``mask + 1``) a sync frame names (read from the bytes directly: this
        runs for every sync, in the receive interrupt)."""
        word = int.from_bytes(data, "little")
        high = (word >> self.high_shift) & ((1 << self.high_bits) - 1)
        return data[COUNTER_BYTE] | (high << 8)


class BusSpec:
    """Every message of one bus, from one or more DBC files; by name, by id and per node."""

    def __init__(self, paths: Iterable[str | os.PathLike[str]]) -> None:
        self.paths = tuple(Path(p) for p in paths)
        self.secoc_key_id: int | None = None  # set on the secured bus (:meth:`secured`)
        self.plain: BusSpec = self  # the bus without SecOC (itself, unless secured)
        self.databases: list[Database] = []
        self.messages: list[MessageSpec] = []
        self.by_name: dict[str, MessageSpec] = {}
        self.by_id: dict[int, MessageSpec] = {}
        self.nodes: list[str] = []
        data_ids: dict[int, str] = {}
        for path in self.paths:
            db = load_database(path)
            self.databases.append(db)
            for node in db.nodes:
                if node.name not in self.nodes:
                    self.nodes.append(node.name)
            for m in db.messages:
                spec = _message_spec(db, m, path.name)
                for key, table, what in ((spec.name, self.by_name, "name"),
                                         (spec.frame_id, self.by_id, "id")):
                    other = table.get(key)  # type: ignore[call-overload]
                    if other is not None:
                        shown = f"0x{key:X}" if what == "id" else key
                        raise DbcError(f"message {what} {shown} twice: {other.name} "
                                       f"({other.source}) and {spec.name} ({spec.source})")
                if spec.e2e is not None:
                    if spec.e2e.data_id in data_ids:
                        raise DbcError(f"E2E data id {spec.e2e.data_id} twice: "
                                       f"{data_ids[spec.e2e.data_id]} and {spec.name}")
                    data_ids[spec.e2e.data_id] = spec.name
                self.messages.append(spec)
                self.by_name[spec.name] = spec
                self.by_id[spec.frame_id] = spec
        for node in self.nodes:
            ends = [m.name for m in self.sent_by((node,)) if m.tick_end]
            if len(ends) > 1:
                raise DbcError(f"node {node} has more than one {TICK_END_ATTR} message: "
                               f"{', '.join(ends)}")

    def secured(self, project_key: bytes, key_id: int) -> BusSpec:
        """The same bus with SecOC on: every ``SecOC`` message becomes its secured frame, keyed
        by ``derive_key(project_key, key_id, ECU)``, ECU the name of its DBC file."""
        out = copy.copy(self.plain)
        keys: dict[str, MacKey] = {}
        out.messages = []
        for m in self.plain.messages:
            if m.secoc_capable:  # the plain bus's messages: none secured yet
                assert m.e2e is not None
                ecu = Path(m.source).stem
                if ecu not in keys:
                    keys[ecu] = MacKey(derive_key(project_key, key_id, ecu))
                m = replace(m, length=SECURED_LENGTH, message=_secured_message(m.message),
                            secoc=SecOcLayout(m.e2e.data_id, m.layout.length, keys[ecu]))
            out.messages.append(m)
        out.by_name = {m.name: m for m in out.messages}
        out.by_id = {m.frame_id: m for m in out.messages}
        out.secoc_key_id = key_id
        return out

    def __iter__(self) -> Iterator[MessageSpec]:
        return iter(self.messages)

    def __len__(self) -> int:
        return len(self.messages)

    def __getitem__(self, name: str) -> MessageSpec:
        try:
            return self.by_name[name]
        except KeyError:
            raise DbcError(f"no message {name!r} on this bus "
                           f"({', '.join(self.by_name)})") from None

    def sent_by(self, nodes: Iterable[str]) -> list[MessageSpec]:
        """COM messages sent by any of ``nodes``, in DBC order (no ``DiagRole`` message)."""
        ns = set(nodes)
        return [m for m in self.messages if ns.intersection(m.senders) and m.diag_role is None]

    def received_by(self, nodes: Iterable[str]) -> list[MessageSpec]:
        """COM messages with a signal received by any of ``nodes`` (and not sent by them)."""
        ns = set(nodes)
        return [m for m in self.messages if ns & m.receivers and not ns.intersection(m.senders)
                and m.diag_role is None]

    def diag_ids(self, node: str) -> tuple[int, int, int | None]:
        """``(physical request, physical response, functional request)`` ids of ``node``'s UDS
        channel: the ``PhysReq`` message it receives, the ``PhysResp`` one it sends, and the
        bus's ``FuncReq`` (None if the bus has none). DbcError if the node has no channel."""
        req = [m.frame_id for m in self.messages
               if m.diag_role == DIAG_PHYS_REQ and node in m.receivers]
        resp = [m.frame_id for m in self.messages
                if m.diag_role == DIAG_PHYS_RESP and node in m.senders]
        func = [m.frame_id for m in self.messages if m.diag_role == DIAG_FUNC_REQ]
        if len(req) != 1 or len(resp) != 1 or len(func) > 1:
            raise DbcError(f"node {node}: needs one {DIAG_ATTR} {DIAG_PHYS_REQ} message it "
                           f"receives and one {DIAG_PHYS_RESP} it sends (found {len(req)} and "
                           f"{len(resp)}), and at most one {DIAG_FUNC_REQ} on the bus")
        return req[0], resp[0], func[0] if func else None

    def tx_order(self, nodes: Iterable[str]) -> list[MessageSpec]:
        """What ``nodes`` send, in the order a tick sends it: DBC order, tick-end frames last."""
        sent = self.sent_by(nodes)
        return [m for m in sent if not m.tick_end] + [m for m in sent if m.tick_end]

    def live_signals(self, node: str) -> list[tuple[MessageSpec, int]]:
        """What a workshop tool reads live from ``node`` (UDS 0x22, ``DID_LIVE_BASE + i``): the
        payload signals of its COM messages, ``(message, signal index)`` in DBC order."""
        return [(m, i) for m in self.sent_by([node]) for i in m.payload_indices]

    def choices(self, message: str, signal: str) -> dict[int, str]:
        """The value table of ``message.signal`` (DbcError if it has none)."""
        table = self[message].choices.get(signal)
        if not table:
            raise DbcError(f"{message}.{signal} has no value table")
        return table

    def merged_dbc_text(self) -> str:
        """One DBC holding every message and node of the bus, for tools that take one file
        (``cantools decode``); written beside each run as ``bus.dbc``."""
        merged = cantools.database.load_file(str(self.paths[0]), database_format="dbc")
        nodes = list(merged.nodes)
        for path in self.paths[1:]:
            merged.add_dbc_file(str(path))  # takes the last file's nodes and definitions
            nodes += [n for n in merged.nodes if n.name not in {x.name for x in nodes}]
        merged.nodes[:] = nodes
        secured = {m.name: m.message for m in self.messages if m.secoc is not None}
        merged.messages[:] = [secured.get(m.name, m) for m in merged.messages]
        if secured and merged.dbc is not None:  # the secured frames are FD: say so
            merged.dbc.attribute_definitions.setdefault(
                "VFrameFormat", dbc_writer.ATTRIBUTE_DEFINITION_VFRAMEFORMAT)
        merged.refresh()
        return merged.as_dbc_string()
