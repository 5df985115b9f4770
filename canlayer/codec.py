"""Raw-integer pack/unpack of one CAN frame: :class:`FrameLayout`.

Every scale factor in the DBCs is a power of two with offset 0, so a raw signal *is* the
firmware's Q value and no float is ever involved between the firmware and the bus. The layout is
built once from the DBC (``canlayer.dbc``); the per-frame work is a few shifts and masks per
signal, several times faster than ``cantools.Message.encode``/``decode`` and bit-exact with them
(``scaling=False``, tested by property tests).

A frame of up to 8 bytes is one little-endian unsigned 64-bit word (``U64``: the arithmetic on
it is ``uint64_t`` arithmetic, which the width-checked mode follows). Longer frames (CAN FD) are
not used on this bench and are refused by ``canlayer.dbc``.

Values travel as tuples of raw ints in DBC signal order, E2E fields included, e.g. for
``ETB_SENSORS``: ``(crc, counter, tps1_adc_raw, tps2_adc_raw, i_motor_a_q10)``.

Only little-endian (Intel), non-multiplexed, integer signals exist here; ``canlayer.dbc`` refuses
anything else rather than encoding it wrongly.
"""
# fxp: tick

from __future__ import annotations

from canlayer.intwidth import I64, U32, U64

MAX_FRAME_BYTES = 8


class SignalField:
    """Placement of one signal in the frame and its raw limits.

    ``lo``/``hi`` are the limits of the signal's bit width; ``lo_raw``/``hi_raw`` the DBC's
    physical ``[min|max]`` in raw units (the range a sender saturates to and a receiver accepts).
    """

    __slots__ = ("name", "shift", "bits", "mask", "signed", "lo", "hi", "lo_raw", "hi_raw",
                 "sign_bit", "wrap")

    name: str
    shift: int
    bits: int
    mask: U32
    signed: bool
    lo: I64
    hi: I64
    lo_raw: I64
    hi_raw: I64
    sign_bit: U32
    wrap: I64

    def __init__(self, name: str, shift: int, bits: int, signed: bool, lo_raw: int,
                 hi_raw: int) -> None:
        if not 1 <= bits <= 32:
            raise ValueError(f"{name}: {bits}-bit signals are not supported (1..32)")
        self.name = name
        self.shift = shift
        self.bits = bits
        self.mask = (1 << bits) - 1
        self.signed = signed
        self.lo = -(1 << (bits - 1)) if signed else 0
        self.hi = (1 << (bits - 1)) - 1 if signed else self.mask
        self.lo_raw = lo_raw
        self.hi_raw = hi_raw
        self.sign_bit = 1 << (bits - 1)
        self.wrap = 1 << bits

    def __repr__(self) -> str:
        return f"SignalField({self.name}, start={self.shift}, bits={self.bits})"


class FrameLayout:
    """Raw-integer encoder/decoder of one message (``frame_id``, ``name``, ``length`` bytes).

    ``fields`` are in DBC signal order; ``names`` their signal names.
    """

    __slots__ = ("frame_id", "name", "length", "fields", "names", "_pack_spec")

    frame_id: U32
    length: int

    def __init__(self, frame_id: int, name: str, length: int,
                 fields: tuple[SignalField, ...]) -> None:
        self.frame_id = frame_id
        self.name = name
        self.length = length
        self.fields = fields
        self.names = tuple(f.name for f in fields)
        self._pack_spec = tuple((f.lo, f.hi, f.mask, f.shift) for f in fields)  # pack's reads
        if not 0 <= length <= MAX_FRAME_BYTES:
            raise ValueError(f"{name}: {length}-byte frames are not supported (0..8)")

    def __repr__(self) -> str:
        return f"FrameLayout({self.name}, id=0x{self.frame_id:X}, dlc={self.length})"

    def index(self, signal: str) -> int:
        """Position of ``signal`` in the value tuples (KeyError with the choices if absent)."""
        try:
            return self.names.index(signal)
        except ValueError:
            raise KeyError(f"{self.name} has no signal {signal!r} ({', '.join(self.names)})") \
                from None

    def pack(self, values: tuple[int, ...] | list[int]) -> bytearray:
        """Pack raw ints (signal order) into a frame; each is checked to its bit width.

        The range checked is the signal's width, not the DBC's ``[min|max]`` (saturating to that
        is the sender's binding's job, see ``canlayer.com``); an out-of-width value is a bug and
        raises ``ValueError`` instead of being silently truncated.
        """
        spec = self._pack_spec
        if len(values) != len(spec):
            raise ValueError(f"{self.name}: expected {len(spec)} values {self.names}, "
                             f"got {len(values)}")
        word: U64 = 0
        lo: I64
        hi: I64
        mask: U64  # (uint64_t) mask: the masked value is the uint64 the field is or-ed in as
        i = 0
        for lo, hi, mask, shift in spec:
            v = values[i]
            if v < lo or v > hi:
                self._out_of_width(values)
            word |= (v & mask) << shift
            i += 1
        return bytearray(word.to_bytes(self.length, "little"))

    def _out_of_width(self, values: tuple[int, ...] | list[int]) -> None:
        for f, v in zip(self.fields, values, strict=True):
            if v < f.lo or v > f.hi:
                raise ValueError(f"{self.name}.{f.name}: raw value {v} outside {f.bits}-bit "
                                 f"range [{f.lo}, {f.hi}]")

    def unpack(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Unpack a frame into raw ints (signal order), signed signals sign-extended."""
        n = self.length
        if len(data) != n:
            if len(data) < n:
                raise ValueError(f"{self.name}: {len(data)} bytes, expected {n}")
            data = data[:n]
        word: U64 = int.from_bytes(data, "little")
        out = []
        for f in self.fields:
            v: I64 = (word >> f.shift) & f.mask
            if f.signed and v & f.sign_bit:
                v -= f.wrap
            out.append(v)
        return tuple(out)

    def unpack_dict(self, data: bytes | bytearray) -> dict[str, int]:
        """:meth:`unpack` as ``{signal name: raw}`` (logs and tests, not the tick)."""
        return dict(zip(self.names, self.unpack(data), strict=True))
