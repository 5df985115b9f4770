"""Flash images: one calibration (or application configuration) of one ECU, checksummed and
authenticated. The layout is declared once, here, with ``construct``; the builder (``hil image
build``) uses it, and the ECU's boot manager will.

An image is three parts, little-endian, packed (no padding)::

    header   32 bytes  HEADER below (magic ... header_crc)
    payload   N bytes  one entry per declared parameter, in declaration order
    tag      32 bytes  HMAC-SHA256(key, header + payload)

Header (``HEADER``; ``header_fields()`` gives the offsets, a test pins them):

======  ====  ===============  ==========================================================
offset  size  field            meaning
======  ====  ===============  ==========================================================
0       4     magic            ``b"HBIM"``
4       2     format_version   ``FORMAT_VERSION`` (1); another is refused
6       1     target           ECU id (``TARGET_IDS``: each ECU declares its own)
7       1     kind             ``IMAGE_KINDS``: calibration 1, configuration 2
8       2     sw_major         software version major.minor.patch (0..65535 each)
10      2     sw_minor
12      2     sw_patch
14      2     param_count      entries in the payload
16      4     layout_id        CRC-32 of the declaration's layout (``layout_id``)
20      4     payload_length   N (at most ``MAX_PAYLOAD``)
24      4     payload_crc      CRC-32 of the payload
28      4     header_crc       CRC-32 of bytes 0..27
======  ====  ===============  ==========================================================

CRC-32 is ``zlib.crc32`` (the IEEE 802.3 CRC: polynomial 0x04C11DB7 reflected, initial value
and final XOR 0xFFFFFFFF; check value 0xCBF43926 for ``b"123456789"``).

Payload entries, derived from the declaration (``canlayer.params``):

====  =======  ===========================================================================
kind  entry    encoding
====  =======  ===========================================================================
bool  u8       0 or 1
enum  u8       the label's index (at most 256 labels)
int   int32    the value (the declared range must fit)
real  int64    Q(k).(62-k): raw = value * 2**(62-k), where k >= 0 is the least with
               max(|lo|, |hi|) < 2**k; so |raw| < 2**62 + 1 for every declared value
====  =======  ===========================================================================

A real's resolution is ``2**-(62-k)`` (``frac_bits``): 2.3e-13 for a range up to 1e6, 2.2e-19
below 1. Rounding: half up, as the firmware's ``q()`` (``floor(value * 2**n + 1/2)``, computed
exactly); if the decoded value would then fall outside ``[lo, hi]`` (a bound that is not a
multiple of the resolution), the raw value moves one step inwards. So an image never holds a
value the declaration refuses. Decoding gives the float of fewest significant digits inside
``[lo, hi]`` whose encoding is the stored raw value (``decode_real``): within half a step of
``raw / 2**n`` (one step next to a bound that is no multiple of the step), and encoding it again
gives the same raw value, so an image rebuilt from decoded values is the same byte for byte. A
value of up to 15 significant digits comes back as written (1e-06 as 1e-06, not as
9.999999999999159e-07) unless a decimal as short shares its raw value, and a real within a
factor 1024 of its range's largest magnitude comes back exactly, whatever its digits.

The layout id is the CRC-32 of the lines ``name:kind`` (reals ``name:real:q<frac_bits>``,
enums ``name:enum:label|label|...``), joined by newlines, in declaration order: a renamed,
reordered, added or removed parameter, a kind, a Q format or an enum's labels changed, and an
image built against the old declaration is refused.

Offline and boot code: it runs when an image is built or checked, never in the 1 ms tick
(floats allowed; no ``# fxp: tick`` marker). Reads are bounded: an image has at most
``MAX_IMAGE_SIZE`` bytes, a key file ``MAX_KEY_FILE`` bytes.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import re
import stat
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

from construct import (
    Bytes,
    Checksum,
    ChecksumError,
    Construct,
    Enum,
    Int8ul,
    Int16ul,
    Int32sl,
    Int32ul,
    Int64sl,
    RawCopy,
    Struct,
    this,
)

from canlayer.params import CalibrationError, Param, ParamSet

__all__ = [
    "FORMAT_VERSION",
    "HEADER",
    "HEADER_FIELDS",
    "HEADER_SIZE",
    "IMAGE_KINDS",
    "MAGIC",
    "MAX_IMAGE_SIZE",
    "MAX_PAYLOAD",
    "TAG_SIZE",
    "TARGET_IDS",
    "Entry",
    "Image",
    "ImageError",
    "KeyFileError",
    "Layout",
    "build_image",
    "crc32",
    "header_fields",
    "layout",
    "load_key",
    "parse_image",
    "read_header",
]

MAGIC = b"HBIM"
FORMAT_VERSION = 1
#: target name -> the ECU id in the header, filled by each ECU's declaration
#: (``firmware.node.EcuDefinition.image_id``: :func:`register_target`); an id is never reused
TARGET_IDS: dict[str, int] = {}
#: image kind -> its id in the header
IMAGE_KINDS: dict[str, int] = {"calibration": 1, "configuration": 2}
TAG_SIZE = 32  # HMAC-SHA256
KEY_SIZE = 32
MAX_IMAGE_SIZE = 64 * 1024  # an NVM bank holds one image of at most this size
MAX_KEY_FILE = 4096
DEV_KEY_PATH = Path(__file__).resolve().parents[1] / "keys" / "dev.key"  # the default key
VERSION_MAX = 0xFFFF
REAL_BITS = 62  # a real's raw value and its integer bits: |raw| < 2**62 + 1 fits an int64

# ------------------------------------------------------------------------------ declaration
HEADER_FIELDS = Struct(
    "magic" / Bytes(4),
    "format_version" / Int16ul,
    "target" / Int8ul,  # the ECU id: TARGET_IDS
    "kind" / Enum(Int8ul, **IMAGE_KINDS),
    "sw_major" / Int16ul,
    "sw_minor" / Int16ul,
    "sw_patch" / Int16ul,
    "param_count" / Int16ul,
    "layout_id" / Int32ul,
    "payload_length" / Int32ul,
    "payload_crc" / Int32ul,
)
HEADER = Struct(
    "fields" / RawCopy(HEADER_FIELDS),
    "header_crc" / Checksum(Int32ul, lambda data: zlib.crc32(data), this.fields.data),
)
HEADER_SIZE = HEADER.sizeof()
MAX_PAYLOAD = MAX_IMAGE_SIZE - HEADER_SIZE - TAG_SIZE
#: the payload entry of each kind
ENTRY: dict[str, Construct] = {"bool": Int8ul, "enum": Int8ul, "int": Int32sl, "real": Int64sl}


def register_target(name: str, image_id: int) -> None:
    """Declare that images with ECU id ``image_id`` are for target ``name`` (each ECU's
    declaration does, once); a second target on one id, or one target on two, is refused."""
    if not 1 <= image_id <= 255:
        raise ImageError(f"image id {image_id} of {name}: 1..255 expected")
    known = TARGET_IDS.get(name)
    other = next((t for t, i in TARGET_IDS.items() if i == image_id and t != name), None)
    if known not in (None, image_id) or other is not None:
        raise ImageError(f"image id {image_id} of {name}: "
                         + (f"{name} has id {known}" if known not in (None, image_id)
                            else f"taken by {other}"))
    TARGET_IDS[name] = image_id


def target_name(image_id: int) -> str | None:
    """The target of ECU id ``image_id`` (None: no declared target has it)."""
    return next((t for t, i in TARGET_IDS.items() if i == image_id), None)


def header_fields() -> list[tuple[str, int, int]]:
    """``(name, offset, size)`` of every header field, ``header_crc`` last."""
    out, offset = [], 0
    for sc in (*HEADER_FIELDS.subcons, HEADER.subcons[1]):
        size = sc.sizeof()
        out.append((sc.name, offset, size))
        offset += size
    return out


def version_text(version: tuple[int, int, int]) -> str:
    """``(1, 2, 3)`` -> ``"1.2.3"``."""
    return ".".join(map(str, version))


def crc32(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


class ImageError(ValueError):
    """A malformed, corrupted, foreign or unauthentic image; the message is one line."""


class KeyFileError(ImageError):
    """A key file that is missing, unreadable or not one line of 64 hex digits."""


# ------------------------------------------------------------------------------ layout
@dataclass(frozen=True)
class Entry:
    """One payload entry: where it is and how it is encoded."""

    name: str
    kind: str
    offset: int
    size: int
    frac_bits: int | None  # reals only: raw = value * 2**frac_bits

    @property
    def resolution(self) -> float | None:
        return None if self.frac_bits is None else 2.0 ** -self.frac_bits


@dataclass(frozen=True)
class Layout:
    """The payload layout a declaration gives: its entries, size, id and construct."""

    entries: tuple[Entry, ...]
    payload_size: int
    layout_id: int
    payload: Construct = field(repr=False, compare=False)

    @property
    def image_size(self) -> int:
        return HEADER_SIZE + self.payload_size + TAG_SIZE


def real_frac_bits(p: Param) -> int:
    """The Q format of a real: 62 - k fraction bits, k the least ``k >= 0`` with
    ``max(|lo|, |hi|) < 2**k``."""
    assert p.lo is not None and p.hi is not None
    m = max(abs(p.lo), abs(p.hi))
    k = 0
    while m >= 2.0 ** k:
        k += 1
    if k > REAL_BITS:
        raise ValueError(f"parameter {p.name!r}: range [{p.lo}, {p.hi}] too large for an image")
    return REAL_BITS - k


def _layout_line(p: Param) -> str:
    if p.kind == "real":
        return f"{p.name}:real:q{real_frac_bits(p)}"
    if p.kind == "enum":
        return f"{p.name}:enum:{'|'.join(p.choices)}"
    return f"{p.name}:{p.kind}"


@lru_cache(maxsize=32)
def layout(params: ParamSet) -> Layout:
    """The payload layout of ``params`` (``ValueError`` for a declaration no image can hold:
    an int range beyond int32, an enum of more than 256 labels, too many parameters)."""
    entries, offset = [], 0
    for p in params:
        if p.kind == "int":
            assert p.lo is not None and p.hi is not None
            if p.lo < -(1 << 31) or p.hi >= 1 << 31:
                raise ValueError(f"parameter {p.name!r}: range [{p.lo}, {p.hi}] beyond int32")
        if p.kind == "enum" and len(p.choices) > 256:
            raise ValueError(f"parameter {p.name!r}: more than 256 labels for a u8")
        size = ENTRY[p.kind].sizeof()
        frac = real_frac_bits(p) if p.kind == "real" else None
        entries.append(Entry(p.name, p.kind, offset, size, frac))
        offset += size
    if offset > MAX_PAYLOAD or len(entries) > 0xFFFF:
        raise ValueError(f"{len(entries)} parameters ({offset} bytes) exceed an image")
    text = "\n".join(_layout_line(p) for p in params).encode()
    payload = Struct(*(p.name / ENTRY[p.kind] for p in params))
    return Layout(tuple(entries), offset, crc32(text), payload)


def layout_id(params: ParamSet) -> int:
    return layout(params).layout_id


# ------------------------------------------------------------------------------ encoding
def encode_real(value: float, e: Entry, p: Param) -> int:
    """Physical value to its Q format: half up, then inside ``[lo, hi]`` (module docstring)."""
    assert e.frac_bits is not None and p.lo is not None and p.hi is not None
    scale = 1 << e.frac_bits
    raw = math.floor(Fraction(value) * scale + Fraction(1, 2))
    for _ in range(4):  # one step at most in practice
        if raw / scale < p.lo:
            raw += 1
        elif raw / scale > p.hi:
            raw -= 1
        else:
            return raw
    raise ImageError(f"{p.name}={value!r} has no encoding inside [{p.lo}, {p.hi}]")


def decode_real(raw: int, e: Entry, p: Param) -> float:
    """The stored value as a float: the one with the shortest decimal form (at most 17
    significant digits) inside ``[lo, hi]`` whose encoding is ``raw``, so that 1e-06 comes back
    as 1e-06 and not as 9.999999999999159e-07 (``raw / 2**n``, the fallback if none is)."""
    assert e.frac_bits is not None and p.lo is not None and p.hi is not None
    exact = raw / (1 << e.frac_bits)
    if math.isfinite(exact):
        for digits in range(1, 18):
            v = float(f"{exact:.{digits}g}")
            if p.lo <= v <= p.hi and encode_real(v, e, p) == raw:
                return v
    return exact


def _encode(p: Param, e: Entry, value: float | int) -> int:
    if p.kind == "real":
        return encode_real(float(value), e, p)
    return int(value)


def _decode(p: Param, e: Entry, raw: int) -> float | int:
    return decode_real(raw, e, p) if p.kind == "real" else raw


# ------------------------------------------------------------------------------ build
def _check_version(version: object) -> tuple[int, int, int]:
    if (not isinstance(version, tuple) or len(version) != 3
            or not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= VERSION_MAX
                       for x in version)):
        raise ImageError(f"bad software version {version!r}: three integers 0..{VERSION_MAX}")
    return version


def _check_key(key: object) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_SIZE:
        raise ImageError(f"bad key: {KEY_SIZE} bytes expected")
    return bytes(key)


def build_image(params: ParamSet, target: str, values: Mapping[str, object] | None,
                version: tuple[int, int, int], key: bytes, kind: str = "calibration") -> bytes:
    """The image of ``values`` (overrides of the defaults, as a calibration file holds them)
    for ``target``. The values are resolved through ``params.resolve`` first, so a value out
    of range, of the wrong type or breaking a rule is refused (``CalibrationError``) and never
    reaches an image; so is a set whose rules break only once rounded to the payload's fixed
    point (``a < b`` with ``b`` below the resolution). Bad target, kind, version or key:
    ``ImageError``."""
    if target not in TARGET_IDS:
        raise ImageError(f"no image id for target {target!r} "
                         f"(known: {', '.join(TARGET_IDS)})")
    if kind not in IMAGE_KINDS:
        raise ImageError(f"unknown image kind {kind!r} (known: {', '.join(IMAGE_KINDS)})")
    major, minor, patch = _check_version(version)
    key = _check_key(key)
    resolved = params.resolve(values)
    lay = layout(params)
    raw = {e.name: _encode(params[e.name], e, resolved[e.name]) for e in lay.entries}
    try:  # ranges hold by construction; a rule may not after rounding (a < b, b tiny)
        params.check({e.name: _decode(params[e.name], e, raw[e.name]) for e in lay.entries})
    except CalibrationError as exc:
        raise CalibrationError(f"{exc} (after rounding to the image's fixed point)") from None
    payload = lay.payload.build(raw)
    assert len(payload) == lay.payload_size
    header = HEADER.build({"fields": {"value": {
        "magic": MAGIC, "format_version": FORMAT_VERSION, "target": TARGET_IDS[target],
        "kind": kind,
        "sw_major": major, "sw_minor": minor, "sw_patch": patch,
        "param_count": len(lay.entries), "layout_id": lay.layout_id,
        "payload_length": len(payload), "payload_crc": crc32(payload)}}})
    body = header + payload
    return body + hmac.new(key, body, hashlib.sha256).digest()


# ------------------------------------------------------------------------------ parse
@dataclass(frozen=True)
class Header:
    """The decoded header of an image whose magic, format version and checksum are good."""

    format_version: int
    target: str
    target_id: int
    kind: str
    kind_id: int
    version: tuple[int, int, int]
    param_count: int
    layout_id: int
    payload_length: int
    payload_crc: int
    header_crc: int

    @property
    def version_text(self) -> str:
        return version_text(self.version)


@dataclass(frozen=True)
class Image:
    """A parsed image: its header, the decoded physical values (as ``ParamSet.resolve`` gives
    them: flags 0/1, enums their index) and the result of every check.

    ``tag_ok`` is None when no key was given. ``values`` is None when the layout is not the
    declaration's (the payload cannot be read). ``errors`` holds the one-line message of
    every failed check, in the order they are made."""

    header: Header
    size: int
    expected_layout_id: int
    layout_ok: bool
    crc_ok: bool
    tag_ok: bool | None
    values_ok: bool
    values: dict[str, float | int] | None
    raw: dict[str, int] | None
    errors: tuple[str, ...]

    @property
    def target(self) -> str:
        return self.header.target

    @property
    def kind(self) -> str:
        return self.header.kind

    @property
    def version(self) -> tuple[int, int, int]:
        return self.header.version

    @property
    def ok(self) -> bool:
        return not self.errors


def read_header(blob: bytes) -> Header:
    """The header of ``blob``, after the checks that need nothing but the header and the
    blob's size: ``ImageError`` for a short or oversized blob, a bad magic, an unknown format
    version, a header checksum mismatch, an unknown target or kind id, a length mismatch."""
    if not isinstance(blob, bytes | bytearray | memoryview):
        raise ImageError(f"an image is bytes, got {type(blob).__name__}")
    blob = bytes(blob)
    n = len(blob)
    if n > MAX_IMAGE_SIZE:
        raise ImageError(f"image too large: {n} bytes (at most {MAX_IMAGE_SIZE})")
    if n < HEADER_SIZE:
        raise ImageError(f"image too short: {n} bytes, the header alone is {HEADER_SIZE}")
    f = HEADER_FIELDS.parse(blob)
    if f.magic != MAGIC:
        raise ImageError(f"not an image: bad magic {f.magic!r} (expected {MAGIC!r})")
    if f.format_version != FORMAT_VERSION:
        raise ImageError(f"unknown image format version {f.format_version} "
                         f"(this build reads {FORMAT_VERSION})")
    try:
        h = HEADER.parse(blob)
    except ChecksumError:
        stored = Int32ul.parse(blob[HEADER_SIZE - 4:HEADER_SIZE])
        raise ImageError(f"header checksum mismatch: stored 0x{stored:08x}, computed "
                         f"0x{crc32(blob[:HEADER_SIZE - 4]):08x}") from None
    target = target_name(f.target)
    if target is None:
        raise ImageError(f"unknown target id {f.target} in the header")
    if not isinstance(f.kind, str):
        raise ImageError(f"unknown image kind id {int(f.kind)} in the header")
    expected = HEADER_SIZE + f.payload_length + TAG_SIZE
    if f.payload_length > MAX_PAYLOAD or n != expected:
        raise ImageError(f"length mismatch: the header says {HEADER_SIZE} + {f.payload_length}"
                         f" + {TAG_SIZE} = {expected} bytes, the image has {n}")
    return Header(FORMAT_VERSION, target, int(f.target), str(f.kind), int(f.kind),
                  (f.sw_major, f.sw_minor, f.sw_patch), f.param_count, f.layout_id,
                  f.payload_length, f.payload_crc, h.header_crc)


def parse_image(blob: bytes, params: ParamSet, key: bytes | None, *,
                target: str | None = None, kind: str | None = None,
                strict: bool = True) -> Image:
    """Check and decode ``blob`` against the declaration ``params``.

    Structural faults (see :func:`read_header`) always raise ``ImageError``. The others are
    checked in this order: the target (if ``target`` is given), the kind (if ``kind`` is),
    the layout id, the payload CRC, the tag (if ``key`` is given), the decoded values against
    the declaration (ranges and rules). ``strict`` (the boot manager): the first failure
    raises ``ImageError``; otherwise (``hil image show``) the :class:`Image` reports them all.
    """
    h = read_header(blob)
    blob = bytes(blob)
    lay = layout(params)
    errors: list[str] = []
    if target is not None and h.target != target:
        errors.append(f"wrong target: the image is for {h.target}, expected {target}")
    if kind is not None and h.kind != kind:
        errors.append(f"wrong image kind: the image holds a {h.kind}, expected a {kind}")
    layout_ok = (h.layout_id == lay.layout_id and h.payload_length == lay.payload_size
                 and h.param_count == len(lay.entries))
    if not layout_ok:
        errors.append(f"wrong parameter layout: the image has 0x{h.layout_id:08x} "
                      f"({h.param_count} parameters, {h.payload_length} bytes), the "
                      f"declaration 0x{lay.layout_id:08x} ({len(lay.entries)} parameters, "
                      f"{lay.payload_size} bytes): built against another declaration")
    end = HEADER_SIZE + h.payload_length
    payload = blob[HEADER_SIZE:end]
    computed = crc32(payload)
    crc_ok = computed == h.payload_crc
    if not crc_ok:
        errors.append(f"payload CRC mismatch: stored 0x{h.payload_crc:08x}, computed "
                      f"0x{computed:08x}")
    tag_ok: bool | None = None
    if key is not None:
        tag = hmac.new(_check_key(key), blob[:end], hashlib.sha256).digest()
        tag_ok = hmac.compare_digest(tag, blob[end:])
        if not tag_ok:
            errors.append("bad authentication tag: the image was not made with this key "
                          "(or was changed after)")
    values: dict[str, float | int] | None = None
    raw: dict[str, int] | None = None
    values_ok = False
    if layout_ok:
        parsed = lay.payload.parse(payload)
        raw = {e.name: int(parsed[e.name]) for e in lay.entries}
        values = {e.name: _decode(params[e.name], e, raw[e.name]) for e in lay.entries}
        try:
            for name, v in values.items():
                params[name].parse(v)
            params.check(values)
            values_ok = True
        except CalibrationError as exc:
            errors.append(f"a value the declaration refuses: {exc}")
    if strict and errors:
        raise ImageError(errors[0])
    return Image(h, len(blob), lay.layout_id, layout_ok, crc_ok, tag_ok, values_ok, values, raw,
                 tuple(errors))


# ------------------------------------------------------------------------------ key file
_HEX64 = re.compile(r"[0-9a-fA-F]{64}", re.ASCII)


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key of a key file: one line of 64 hex digits; lines starting with ``#``
    and blank lines are comments. ``KeyFileError`` (one line naming the file) if it is
    missing, unreadable, not a regular file, too large or not exactly one such line."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise KeyFileError(f"{p}: not a regular file")
            data = fh.read(MAX_KEY_FILE + 1)
    except FileNotFoundError:
        raise KeyFileError(f"{p}: no such key file") from None
    except IsADirectoryError:
        raise KeyFileError(f"{p}: is a directory, not a key file") from None
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read it: {exc.strerror or exc}") from None
    if len(data) > MAX_KEY_FILE:
        raise KeyFileError(f"{p}: too large for a key file (more than {MAX_KEY_FILE} bytes)")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise KeyFileError(f"{p}: not a key file: not ASCII text") from None
    lines = [ln.strip() for ln in text.splitlines()]
    keys = [ln for ln in lines if ln and not ln.startswith("#")]
    if len(keys) != 1 or not _HEX64.fullmatch(keys[0]):
        got = (f"{len(keys)} lines" if len(keys) != 1
               else f"{len(keys[0])} characters" if len(keys[0]) != 64 else "a non-hex digit")
        raise KeyFileError(f"{p}: not a key file: expected one line of 64 hex digits "
                           f"(32 bytes), got {got}")
    return bytes.fromhex(keys[0])
