"""Bus-side frame codec shared by the ECU adapter and the plant emulator.

``dbc/etb.dbc`` is the single source of truth for frame layout. cantools parses it once; the
per-frame work is then done by :class:`FrameCodec` with precomputed shifts and masks on one
``int.from_bytes(data, "little")``, which is several times faster than
``cantools.Message.encode``/``decode`` (see the numbers in the module's report /
``FrameCodec`` docstring) and, more importantly, works on raw integers end to end: every scale
factor in the DBC is a power of two, so a raw signal *is* the firmware's Q value and no float is
ever involved between the firmware and the bus.

Values are passed as tuples of raw ints in ``signal_names`` order (DBC order), e.g. for
``ETB_SENSORS``: ``(crc, counter, tps1_adc_raw, tps2_adc_raw, i_motor_a_q10)``.
:meth:`FrameCodec.encode_protected` fills counter and CRC (E2E profile 2, via
:func:`firmware.common.e2e.protect`); the values at those two positions are ignored.

Only little-endian (Intel), non-multiplexed, integer signals are supported; anything else in
the DBC is refused with :class:`DbcError` rather than encoded wrongly.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from firmware.common.e2e import protect

DBC_DIR_DEFAULT = Path(__file__).resolve().parents[1] / "dbc"
DBC_FILE_NAME = "etb.dbc"
DBC_DIR_ENV = "HIL_DBC_DIR"

# E2E layout every protected frame of the DBC follows: CRC in byte 0, counter in the low nibble of
# byte 1 (start bit, bit length).
E2E_CRC_FIELD = (0, 8)
E2E_COUNTER_FIELD = (8, 4)


class DbcError(Exception):
    """The DBC is missing, unparsable, or uses a feature this codec does not support."""


def dbc_path() -> Path:
    """Path of ``etb.dbc``: ``$HIL_DBC_DIR/etb.dbc`` if the variable is set, else ``<repo>/dbc``.

    Read at call time so that a test or a bench run can redirect it without re-importing.
    """
    directory = os.environ.get(DBC_DIR_ENV)
    return (Path(directory) if directory else DBC_DIR_DEFAULT) / DBC_FILE_NAME


DBC_PATH = dbc_path()


def load_dbc(path: str | os.PathLike[str] | None = None) -> Database:
    """Load the DBC (default :func:`dbc_path`), raising :class:`DbcError` with one clear line."""
    p = Path(path) if path is not None else dbc_path()
    if not p.is_file():
        hint = "" if path is not None else f" (set {DBC_DIR_ENV} to the directory of {p.name})"
        raise DbcError(f"DBC file not found: {p}{hint}")
    try:
        db = cantools.database.load_file(str(p), database_format="dbc")
    except Exception as exc:  # cantools raises several unrelated types for a bad file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise DbcError(f"cannot parse DBC {p}: {first}") from exc
    if not isinstance(db, Database):
        raise DbcError(f"cannot parse DBC {p}: not a CAN database")
    return db


def _attr(message: Message, name: str) -> int | None:
    """Integer value of a DBC ``BA_`` attribute of ``message`` (None if not set)."""
    dbc = message.dbc
    if dbc is None or name not in dbc.attributes:
        return None
    return int(dbc.attributes[name].value)


class _Field:
    """Precomputed placement of one signal: shift, mask and the raw range of its width."""

    __slots__ = ("name", "shift", "bits", "mask", "signed", "lo", "hi", "sign_bit", "wrap")

    def __init__(self, name: str, shift: int, bits: int, signed: bool) -> None:
        self.name = name
        self.shift = shift
        self.bits = bits
        self.mask = (1 << bits) - 1
        self.signed = signed
        self.lo = -(1 << (bits - 1)) if signed else 0
        self.hi = (1 << (bits - 1)) - 1 if signed else self.mask
        self.sign_bit = 1 << (bits - 1)
        self.wrap = 1 << bits


class FrameCodec:
    """Raw-integer encoder/decoder of one DBC message, bit-exact with cantools (scaling=False).

    Attributes: ``frame_id``, ``name``, ``length`` (bytes), ``is_extended``, ``cycle_time_ms``
    (``GenMsgCycleTime``), ``data_id`` (``E2E_DataId``, None if absent), ``signal_names`` (DBC
    order), ``raw_ranges`` (the DBC's ``[min|max]`` as raw ints), ``crc_index`` and
    ``counter_index`` (positions of the E2E fields in ``signal_names``, None if absent).
    """

    def __init__(self, message: Message) -> None:
        self._check_supported(message)
        self.message = message
        self.frame_id: int = message.frame_id
        self.name: str = message.name
        self.length: int = message.length
        self.is_extended: bool = message.is_extended_frame
        self.cycle_time_ms: int | None = message.cycle_time
        self.data_id: int | None = _attr(message, "E2E_DataId")
        self.signal_names: tuple[str, ...] = tuple(s.name for s in message.signals)
        self._fields: tuple[_Field, ...] = tuple(
            _Field(s.name, s.start, s.length, s.is_signed) for s in message.signals
        )
        self.raw_ranges: tuple[tuple[int, int], ...] = tuple(
            _raw_range(s, f) for s, f in zip(message.signals, self._fields, strict=True)
        )
        self.crc_index = self._find_field(E2E_CRC_FIELD)
        self.counter_index = self._find_field(E2E_COUNTER_FIELD)
        self._all_fields = tuple(enumerate(self._fields))
        self._payload_fields = tuple(
            (i, f)
            for i, f in enumerate(self._fields)
            if i not in (self.crc_index, self.counter_index)
        )

    @staticmethod
    def _check_supported(message: Message) -> None:
        """Refuse what the shift/mask codec would get wrong: big-endian, multiplexed, float."""
        if message.is_multiplexed():
            raise DbcError(f"{message.name}: multiplexed messages are not supported")
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise DbcError(f"{message.name}.{s.name}: big-endian signals are not supported")
            if s.is_float:
                raise DbcError(f"{message.name}.{s.name}: float signals are not supported")

    def _find_field(self, placement: tuple[int, int]) -> int | None:
        for i, f in enumerate(self._fields):
            if (f.shift, f.bits) == placement:
                return i
        return None

    def __repr__(self) -> str:
        return f"FrameCodec({self.name}, id=0x{self.frame_id:X}, dlc={self.length})"

    def _pack(self, fields: Sequence[tuple[int, _Field]], values: Sequence[int]) -> int:
        word = 0
        for i, f in fields:
            v = values[i]
            if v < f.lo or v > f.hi:
                raise ValueError(
                    f"{self.name}.{f.name}: raw value {v} outside {f.bits}-bit range "
                    f"[{f.lo}, {f.hi}]"
                )
            word |= (v & f.mask) << f.shift
        return word

    def encode_raw(self, values: Sequence[int]) -> bytearray:
        """Pack raw ints (``signal_names`` order) into a frame; each is checked to its bit width.

        The range checked is the signal's width, not the DBC's ``[min|max]`` (that is the
        firmware's saturation's job, see ``firmware/etb/signals.py``); an out-of-width value is a
        bug and raises ``ValueError`` instead of being silently truncated.
        """
        if len(values) != len(self._fields):
            raise ValueError(
                f"{self.name}: expected {len(self._fields)} values {self.signal_names}, "
                f"got {len(values)}"
            )
        word = self._pack(self._all_fields, values)
        return bytearray(word.to_bytes(self.length, "little"))

    def encode_protected(self, values: Sequence[int], counter: int) -> bytearray:
        """Like :meth:`encode_raw`, then E2E-protect with ``counter`` (0..15) and ``data_id``.

        The values at ``crc_index`` and ``counter_index`` are ignored (may be anything).
        """
        if self.data_id is None or self.crc_index is None or self.counter_index is None:
            raise DbcError(f"{self.name}: not an E2E-protected message (no E2E_DataId/CRC/counter)")
        if len(values) != len(self._fields):
            raise ValueError(f"{self.name}: expected {len(self._fields)} values, got {len(values)}")
        word = self._pack(self._payload_fields, values)
        data = bytearray(word.to_bytes(self.length, "little"))
        protect(data, counter, self.data_id)
        return data

    def decode_raw(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Unpack a frame into raw ints (``signal_names`` order), signed signals sign-extended."""
        if len(data) < self.length:
            raise ValueError(f"{self.name}: {len(data)} bytes, expected {self.length}")
        word = int.from_bytes(data[: self.length], "little")
        out = []
        for f in self._fields:
            v = (word >> f.shift) & f.mask
            if f.signed and v & f.sign_bit:
                v -= f.wrap
            out.append(v)
        return tuple(out)

    def decode_dict(self, data: bytes | bytearray) -> dict[str, int]:
        """:meth:`decode_raw` as a ``{signal name: raw}`` dict (logs and tests, not hot paths)."""
        return dict(zip(self.signal_names, self.decode_raw(data), strict=True))


def _raw_range(signal: cantools.database.can.Signal, field: _Field) -> tuple[int, int]:
    """The DBC's physical ``[min|max]`` as raw ints (width range where the DBC gives none).

    Exact because the scale is a power of two and the offset 0 (checked in test_signal_map).
    """
    lo = field.lo if signal.minimum is None else round(signal.minimum / signal.scale)
    hi = field.hi if signal.maximum is None else round(signal.maximum / signal.scale)
    return (lo, hi)


class EtbFrames:
    """A :class:`FrameCodec` for every message of the DBC, as attributes and by id.

    ``frames = EtbFrames(); frames.ETB_SENSORS.encode_raw(...)``; ``frames.by_id[0x100]``.
    The annotated names below are the messages the bench code relies on; loading a DBC that
    lacks one of them raises :class:`DbcError`. Other messages are added as attributes too.
    """

    BENCH_SYNC: FrameCodec
    THROTTLE_DEMAND: FrameCodec
    ETB_SENSORS: FrameCodec
    ETB_ACTUATION: FrameCodec
    PLANT_AUX: FrameCodec
    ETB_STATUS: FrameCodec
    ETB_STATUS2: FrameCodec
    ETB_DIAG: FrameCodec

    def __init__(self, db: Database | None = None) -> None:
        self.db = db if db is not None else load_dbc()
        self.by_name: dict[str, FrameCodec] = {}
        self.by_id: dict[int, FrameCodec] = {}
        for message in self.db.messages:
            codec = FrameCodec(message)
            self.by_name[codec.name] = codec
            self.by_id[codec.frame_id] = codec
            setattr(self, codec.name, codec)
        missing = [n for n in type(self).__annotations__ if n not in self.by_name]
        if missing:
            raise DbcError(f"DBC lacks message(s) {', '.join(missing)}")

    def __iter__(self) -> Iterator[FrameCodec]:
        return iter(self.by_name.values())

    def __len__(self) -> int:
        return len(self.by_name)
