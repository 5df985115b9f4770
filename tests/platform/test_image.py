"""Flash images (``canlayer.image``, ``hil image``): the layout pinned the way the firmware pins
its struct sizes, round trips for both targets, every corruption refused with its message, the
key file, and the command line."""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
import struct
import zlib

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from canlayer.image import (
    ENTRY,
    HEADER,
    HEADER_SIZE,
    MAX_IMAGE_SIZE,
    TAG_SIZE,
    TARGET_IDS,
    ImageError,
    KeyFileError,
    build_image,
    crc32,
    header_fields,
    layout,
    load_key,
    parse_image,
    read_header,
)
from canlayer.params import CalibrationError, ParamSet, enum, flag, integer, real
from hil.calfile import read_calibration
from hil.targets import get_target
from tests.clihelp import REPO, error_lines, hil

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
PARAMS = {t: get_target(t).ecu.params for t in ("etb", "winch")}
DEV_KEY = REPO / "keys" / "dev.key"


def _image(target: str = "etb", values: dict | None = None, key: bytes = KEY,
           version: tuple[int, int, int] = (1, 2, 3), kind: str = "calibration") -> bytes:
    return build_image(PARAMS[target], target, values or {}, version, key, kind=kind)


def _forge(header_fields_: dict, payload: bytes, key: bytes = KEY) -> bytes:
    """An image with a valid header checksum and tag around arbitrary fields and payload."""
    header = HEADER.build({"fields": {"value": header_fields_}})
    return header + payload + hmac.new(key, header + payload, hashlib.sha256).digest()


def _fields(blob: bytes) -> dict:
    f = HEADER.parse(blob).fields.value
    return {k: v for k, v in f.items() if not k.startswith("_")}


# ------------------------------------------------------------------------------ the layout
def test_the_header_layout_is_pinned() -> None:
    assert header_fields() == [
        ("magic", 0, 4), ("format_version", 4, 2), ("target", 6, 1), ("kind", 7, 1),
        ("sw_major", 8, 2), ("sw_minor", 10, 2), ("sw_patch", 12, 2), ("param_count", 14, 2),
        ("layout_id", 16, 4), ("payload_length", 20, 4), ("payload_crc", 24, 4),
        ("header_crc", 28, 4)]
    assert HEADER_SIZE == 32 and TAG_SIZE == 32 and MAX_IMAGE_SIZE == 65536
    assert {k: c.sizeof() for k, c in ENTRY.items()} == {"bool": 1, "enum": 1, "int": 4,
                                                         "real": 8}
    assert TARGET_IDS == {"etb": 1, "winch": 2}  # declared by firmware.etb, firmware.winch
    assert crc32(b"123456789") == 0xCBF43926  # the IEEE 802.3 CRC-32's check value


@pytest.mark.parametrize("target,count,payload,size", [("etb", 56, 368, 432),
                                                       ("winch", 52, 290, 354)])
def test_the_targets_payload_and_image_sizes_are_pinned(target, count, payload, size) -> None:
    lay = layout(PARAMS[target])
    assert (len(lay.entries), lay.payload_size, lay.image_size) == (count, payload, size)
    assert [e.name for e in lay.entries] == list(PARAMS[target].names)  # declaration order
    offset = 0
    for e in lay.entries:  # packed: each entry right after the previous one
        assert e.offset == offset and e.size == ENTRY[e.kind].sizeof()
        offset += e.size
    assert len(_image(target)) == size


def test_the_real_q_formats_follow_the_declared_ranges() -> None:
    by_name = {e.name: e for e in layout(PARAMS["etb"]).entries}
    assert by_name["gth_b"].frac_bits == 42  # hi 1e6 < 2**20: Q20.42
    assert by_name["duty_max"].frac_bits == 61  # hi 1.0 < 2**1
    assert by_name["adapt_p_min"].frac_bits == 62  # hi 1e-3 < 2**0
    assert by_name["friction_mode"].frac_bits is None
    for t in PARAMS:
        for e, p in zip(layout(PARAMS[t]).entries, PARAMS[t], strict=True):
            if p.kind == "real":  # the largest magnitude * 2**frac_bits fits int64 with room
                assert max(abs(p.lo), abs(p.hi)) * 2 ** e.frac_bits < 2 ** 62


TOY = ParamSet((
    flag("on", 1, "g", "a flag"),
    enum("mode", ("a", "b", "c"), "c", "g", "an enum"),
    integer("n", "-", -5, -10, 10, "g", "an int"),
    real("x", "V", 1.5, -2.0, 3.0, "g", "a real"),
))


def test_a_toy_image_byte_for_byte() -> None:
    """The whole format against ``struct``, independently of the construct declaration."""
    blob = build_image(TOY, "winch", {}, (1, 2, 3), KEY, kind="configuration")
    layout_text = b"on:bool\nmode:enum:a|b|c\nn:int\nx:real:q60"
    payload = b"\x01\x02" + struct.pack("<i", -5) + struct.pack("<q", 3 << 59)  # 1.5 * 2**60
    head = struct.pack("<4sHBBHHHHIII", b"HBIM", 1, 2, 2, 1, 2, 3, 4,
                       zlib.crc32(layout_text), len(payload), zlib.crc32(payload))
    body = head + struct.pack("<I", zlib.crc32(head)) + payload
    assert blob == body + hmac.new(KEY, body, hashlib.sha256).digest()
    assert len(blob) == 32 + 14 + 32


def test_the_layout_id_covers_names_kinds_q_formats_and_labels() -> None:
    base = layout(TOY).layout_id

    def lid(*params) -> int:
        return layout(ParamSet(params)).layout_id

    f, m, n, x = TOY.params
    assert lid(f, m, n, x) == base  # an equal declaration
    assert lid(f, m, x, n) != base  # reordered
    assert lid(flag("on2", 1, "g", "a flag"), m, n, x) != base  # renamed
    assert lid(f, m, integer("x", "-", 1, -2, 3, "g", "an int"), n) != base  # kind
    assert lid(f, m, n, real("x", "V", 1.5, -2.0, 5.0, "g", "a real")) != base  # Q60 -> Q59
    assert lid(f, m, n, real("x", "V", 1.0, -1.0, 3.9, "g", "a real")) == base  # same Q60
    assert lid(f, enum("mode", ("a", "b", "d"), "a", "g", "an enum"), n, x) != base
    assert lid(f, m, n) != base


# ------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize("target", ["etb", "winch"])
def test_the_default_calibration_round_trips_exactly(target) -> None:
    img = parse_image(_image(target, version=(4, 5, 6)), PARAMS[target], KEY, target=target,
                      kind="calibration")
    assert img.ok and img.crc_ok and img.tag_ok and img.layout_ok and img.values_ok
    assert (img.target, img.kind, img.version) == (target, "calibration", (4, 5, 6))
    assert img.values == PARAMS[target].defaults()
    assert img.header.param_count == len(PARAMS[target])


CHANGED = {
    "etb": {"pos_bandwidth_hz": 12.345678901, "friction_mode": "coulomb", "pos_i_enable": 0,
            "adapt_p_min": 2.5e-9, "adapt_p0": 0.123456789012345, "tps_plaus_ms": 999,
            "gth_b": 987654.3210987654, "gth_a0": 1e-300},
    "winch": {"pid_kp_v_per_rev": 7.25, "control_mode": "ramp_test", "dither_enable": False,
              "encoder_cpr": 1 << 20, "pid_td_s": 1e-12, "valve_max_v": 16.0},
}


def _within_resolution(target: str, decoded: dict, resolved: dict) -> None:
    entries = {e.name: e for e in layout(PARAMS[target]).entries}
    for name, want in resolved.items():
        e = entries[name]
        if e.kind == "real":
            assert abs(decoded[name] - want) <= 1.5 * e.resolution, name
            assert type(decoded[name]) is float
        else:
            assert decoded[name] == want and type(decoded[name]) is int, name


@pytest.mark.parametrize("target", ["etb", "winch"])
def test_changed_values_round_trip_within_the_resolution(target) -> None:
    resolved = PARAMS[target].resolve(CHANGED[target])
    img = parse_image(_image(target, CHANGED[target]), PARAMS[target], KEY, target=target)
    _within_resolution(target, img.values, resolved)
    assert img.values["pos_bandwidth_hz" if target == "etb" else "pid_kp_v_per_rev"] == \
        resolved["pos_bandwidth_hz" if target == "etb" else "pid_kp_v_per_rev"]  # exact
    if target == "etb":
        assert img.values["adapt_p_min"] == 2.5e-9  # tiny against its range, still as written
        assert img.values["gth_a0"] == 0.0  # below the resolution of Q17.45
    get_target(target).ecu.build_calibration(img.values)  # the firmware takes what it decodes


def _calibrations(target: str):
    params = PARAMS[target]

    def value(p):
        if p.kind == "bool":
            return st.integers(0, 1)
        if p.kind == "enum":
            return st.integers(0, len(p.choices) - 1)
        if p.kind == "int":
            return st.integers(int(p.lo), int(p.hi))
        return st.floats(p.lo, p.hi, allow_nan=False, allow_infinity=False)

    return st.lists(st.sampled_from(params.params), max_size=12, unique_by=lambda p: p.name
                    ).flatmap(lambda ps: st.fixed_dictionaries({p.name: value(p) for p in ps}))


@pytest.mark.parametrize("target", ["etb", "winch"])
def test_random_valid_calibrations_round_trip(target) -> None:
    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
    @given(_calibrations(target))
    def check(values):
        try:
            resolved = PARAMS[target].resolve(values)
            blob = _image(target, values)
        except CalibrationError:
            assume(False)  # a random pick broke a cross rule (maybe only once rounded)
        img = parse_image(blob, PARAMS[target], KEY, target=target)
        _within_resolution(target, img.values, resolved)
        PARAMS[target].check(img.values)
        assert _image(target, img.values) == blob  # rebuilt from what it decodes: the same

    check()


@given(st.sampled_from([p for t in PARAMS for p in PARAMS[t] if p.kind == "real"]),
       st.data())
@settings(max_examples=300, deadline=None)
def test_a_real_decodes_inside_its_range_within_half_a_step(p, data) -> None:
    x = data.draw(st.one_of(st.just(p.lo), st.just(p.hi), st.just(math.nextafter(p.lo, p.hi)),
                            st.floats(p.lo, p.hi)))
    tiny = ParamSet([p])
    blob = build_image(tiny, "etb", {p.name: x}, (0, 0, 0), KEY)
    img = parse_image(blob, tiny, KEY)
    e = layout(tiny).entries[0]
    v = img.values[p.name]
    assert p.lo <= v <= p.hi
    assert abs(v - x) <= 1.5 * e.resolution  # both encode to raw: half a step either side
    #                                          (up to one next to a bound, the nudge inwards)
    assert build_image(tiny, "etb", {p.name: v}, (0, 0, 0), KEY) == blob


def test_a_bound_the_q_format_cannot_hold_is_never_crossed() -> None:
    p = real("tiny", "-", 1e-9, 1e-9, 1e-3, "g", "lo is no multiple of 2**-62")
    ps = ParamSet([p])
    img = parse_image(build_image(ps, "etb", {}, (0, 0, 0), KEY), ps, KEY)
    assert img.raw["tiny"] * 2.0 ** -62 >= 1e-9  # rounding alone would give 4611686018 < lo
    assert img.values["tiny"] == 1e-9


# ------------------------------------------------------------------------------ refusals at build
@pytest.mark.parametrize("values,needle", [
    ({"duty_max": 1.5}, "duty_max=1.5 out of range [0.1, 1]"),
    ({"friction_mode": "magic"}, "friction_mode is one of"),
    ({"no_such": 1}, "no_such is not a known parameter"),
    ({"friction_fc_a": 2.0, "friction_fs_a": 1.0}, "must not exceed"),  # a cross rule
])
def test_a_calibration_the_declaration_refuses_never_becomes_an_image(values, needle) -> None:
    with pytest.raises(CalibrationError, match=re.escape(needle)):
        _image("etb", values)


def test_a_rule_that_breaks_only_once_rounded_is_refused_at_build() -> None:
    values = {"deadband_lo_v": 1e-300, "deadband_hi_v": 1.0}  # valve_min_v 0 < 1e-300
    PARAMS["winch"].resolve(values)
    with pytest.raises(CalibrationError, match=re.escape(
            "valve_min_v=0 must be less than deadband_lo_v=0 (after rounding to the image's "
            "fixed point)")):
        _image("winch", values)


@pytest.mark.parametrize("kwargs,needle", [
    ({"target": "dummy"}, "no image id for target 'dummy'"),
    ({"kind": "firmware"}, "unknown image kind 'firmware'"),
    ({"version": (1, 2)}, "bad software version"),
    ({"version": (1, 2, 65536)}, "bad software version"),
    ({"version": (1, True, 3)}, "bad software version"),
    ({"key": b"short"}, "bad key: 32 bytes expected"),
])
def test_bad_build_arguments(kwargs, needle) -> None:
    args = {"target": "etb", "version": (1, 0, 0), "key": KEY, "kind": "calibration", **kwargs}
    with pytest.raises(ImageError, match=needle):
        build_image(PARAMS["etb"], args["target"], {}, args["version"], args["key"],
                    kind=args["kind"])


# ------------------------------------------------------------------------------ corruption
def _refused(blob: bytes, needle: str, decl: str = "etb", key: bytes | None = KEY,
             **kw) -> str:
    with pytest.raises(ImageError, match=needle) as info:
        parse_image(blob, PARAMS[decl], key, **kw)
    text = str(info.value)
    assert "\n" not in text
    return text


def _flip(blob: bytes, i: int, mask: int = 0x01) -> bytes:
    b = bytearray(blob)
    b[i] ^= mask
    return bytes(b)


def test_a_flipped_payload_byte_is_a_crc_error() -> None:
    blob = _image()
    for i in (HEADER_SIZE, HEADER_SIZE + 100, len(blob) - TAG_SIZE - 1):
        _refused(_flip(blob, i), "payload CRC mismatch: stored 0x")
        img = parse_image(_flip(blob, i), PARAMS["etb"], KEY, strict=False)
        assert not img.crc_ok and img.tag_ok is False and img.layout_ok and not img.ok


@pytest.mark.parametrize("i", range(HEADER_SIZE))
def test_a_flipped_header_byte_is_refused(i) -> None:
    needle = ("bad magic" if i < 4 else "unknown image format version" if i < 6
              else "header checksum mismatch")
    _refused(_flip(_image(), i), needle)


def test_a_flipped_tag_byte_and_the_wrong_key_are_tag_errors() -> None:
    blob = _image()
    _refused(_flip(blob, len(blob) - 1), "bad authentication tag")
    _refused(blob, "bad authentication tag", key=OTHER_KEY)
    img = parse_image(blob, PARAMS["etb"], OTHER_KEY, strict=False)
    assert img.tag_ok is False and img.crc_ok and img.values == PARAMS["etb"].defaults()
    assert parse_image(blob, PARAMS["etb"], None).tag_ok is None  # no key: not checked


def test_every_truncation_and_an_extra_byte_are_refused() -> None:
    blob = _image()
    for n in range(len(blob)):
        _refused(blob[:n], "image too short" if n < HEADER_SIZE else "length mismatch")
    assert "the image has 433" in _refused(blob + b"\0", "length mismatch")
    _refused(b"", "image too short: 0 bytes, the header alone is 32")
    _refused(bytes(MAX_IMAGE_SIZE + 1), "image too large")


def test_an_etb_image_parsed_as_winch_is_refused() -> None:
    blob = _image("etb")
    _refused(blob, "wrong target: the image is for etb, expected winch", "winch", target="winch")
    text = _refused(blob, "wrong parameter layout", "winch")
    assert "56 parameters, 368 bytes" in text and "52 parameters, 290 bytes" in text
    img = parse_image(blob, PARAMS["winch"], KEY, strict=False, target="winch")
    assert not img.layout_ok and img.values is None and img.crc_ok and img.tag_ok
    assert len(img.errors) == 2
    _refused(_image("etb", kind="configuration"), "wrong image kind", kind="calibration")


def test_a_foreign_declaration_of_the_same_size_is_refused() -> None:
    """Same sizes, another name: only the layout id tells them apart."""
    toy2 = ParamSet([*TOY.params[:3], real("y", "V", 1.5, -2.0, 3.0, "g", "a real")])
    blob = build_image(toy2, "etb", {}, (1, 0, 0), KEY)
    with pytest.raises(ImageError, match="wrong parameter layout"):
        parse_image(blob, TOY, KEY)


def test_header_fields_no_build_makes_are_refused_even_with_good_checksums() -> None:
    good = _image()
    f, payload = _fields(good), good[HEADER_SIZE:-TAG_SIZE]
    _refused(_forge({**f, "format_version": 2}, payload), "unknown image format version 2 "
                                                          r"\(this build reads 1\)")
    _refused(_forge({**f, "target": 9}, payload), "unknown target id 9")
    _refused(_forge({**f, "kind": 0}, payload), "unknown image kind id 0")
    _refused(_forge({**f, "payload_length": 362}, payload), "length mismatch")
    _refused(_forge({**f, "param_count": 53}, payload), "wrong parameter layout")


def test_an_authentic_image_holding_a_refused_value_is_refused() -> None:
    """Made with the key, CRC right, but a raw value outside the declaration (a builder
    bug or a leaked key): still never accepted."""
    params, lay = PARAMS["etb"], layout(PARAMS["etb"])
    raw = parse_image(_image(), params, KEY).raw
    for name, bad, needle in (("friction_mode", 7, "friction_mode is one of"),
                              ("pos_i_enable", 2, "pos_i_enable is a flag"),
                              ("duty_max", 3 << 60, "duty_max=1.5 out of range"),
                              ("tps_range_lo", 4000, "must be less than")):
        payload = lay.payload.build({**raw, name: bad})
        blob = _forge({**_fields(_image()), "payload_crc": crc32(payload)}, payload)
        _refused(blob, "a value the declaration refuses: .*" + needle)


def test_every_single_byte_change_is_detected() -> None:
    blob = _image("winch")
    for i in range(len(blob)):
        for mask in (0x01, 0x80, 0xFF):
            with pytest.raises(ImageError):
                parse_image(_flip(blob, i, mask), PARAMS["winch"], KEY, target="winch")


@given(st.binary(max_size=600), st.integers(0, 3))
@settings(max_examples=300, deadline=None)
def test_random_bytes_are_an_image_error_and_nothing_else(data, prefix) -> None:
    good = _image("winch")
    blob = [data, good[:4] + data, good[:6] + data, good[:HEADER_SIZE] + data][prefix]
    with pytest.raises(ImageError):
        parse_image(blob, PARAMS["winch"], KEY)


def test_read_header_and_non_bytes() -> None:
    h = read_header(_image("winch", version=(1, 0, 65535)))
    assert (h.target, h.target_id, h.kind, h.version_text) == ("winch", 2, "calibration",
                                                               "1.0.65535")
    with pytest.raises(ImageError, match="an image is bytes, got str"):
        read_header("HBIM")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ the key file
def test_the_development_key_file() -> None:
    lines = DEV_KEY.read_text().splitlines()
    assert len(lines) == 2 and lines[0].startswith("#")
    assert "development" in lines[0].lower() and "never for production" in lines[0]
    key = load_key(DEV_KEY)
    assert len(key) == 32 and key.hex() == lines[1]


@pytest.mark.parametrize("content,needle", [
    (None, "no such key file"),
    ("", "expected one line of 64 hex digits \\(32 bytes\\), got 0 lines"),
    ("# only a comment\n", "got 0 lines"),
    ("ab" * 31 + "\n", "got 62 characters"),
    ("ab" * 32 + "\n" + "cd" * 32 + "\n", "got 2 lines"),
    ("xy" * 32 + "\n", "got a non-hex digit"),
    ("\u00e9" * 64, "not ASCII text"),
    ("#" * 5000, "too large for a key file"),
])
def test_bad_key_files(tmp_path, content, needle) -> None:
    f = tmp_path / "k.key"
    if content is not None:
        f.write_text(content, encoding="utf-8")
    with pytest.raises(KeyFileError, match=needle) as info:
        load_key(f)
    assert str(info.value).startswith(str(f))


def test_a_key_file_with_comments_and_blank_lines(tmp_path) -> None:
    f = tmp_path / "k.key"
    f.write_text("# a key\n\n  " + "AB" * 32 + "  \n# end\n")
    assert load_key(f) == bytes([0xAB] * 32)
    with pytest.raises(KeyFileError, match="is a directory"):
        load_key(tmp_path)
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_key("/dev/null")


# ------------------------------------------------------------------------------ hil image
def test_hil_image_build_then_show(tmp_path) -> None:
    cal = tmp_path / "c.toml"
    cal.write_text('pos_bandwidth_hz = 12.5\nfriction_mode = "coulomb"\nadapt_p_min = 2.5e-9\n')
    out = tmp_path / "sub" / "etb.img"
    r = hil("image", "build", "--target", "etb", "--cal", str(cal), "--version", "1.2.3",
            "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"wrote {out}: etb calibration image, version 1.2.3, 432 bytes")
    values = {**PARAMS["etb"].resolve(read_calibration(cal, PARAMS["etb"]))}
    assert parse_image(out.read_bytes(), PARAMS["etb"], load_key(DEV_KEY)).values == values

    r = hil("image", "show", str(out))
    assert r.returncode == 0 and r.stderr == "", r.stderr
    for needle in ("etb calibration image, version 1.2.3, 432 bytes", "payload CRC ",
                   "tag              HMAC-SHA256: ok", "friction_mode", "coulomb",
                   "adapt_p_min", "2.5e-09", "pos_bandwidth_hz", "12.5  Hz"):
        assert needle in r.stdout, needle
    r = hil("image", "show", str(out), "--json")
    d = json.loads(r.stdout)
    assert (d["ok"], d["crc_ok"], d["tag_ok"], d["layout_ok"]) == (True, True, True, True)
    assert {p["name"]: p["value"] for p in d["parameters"]} == values

    other = tmp_path / "other.key"
    other.write_text("# test key\n" + "11" * 32 + "\n")
    r = hil("image", "show", str(out), "--key", str(other))
    assert r.returncode == 1, r.stderr
    assert "tag              HMAC-SHA256: BAD (not made with this key)" in r.stdout
    assert error_lines(r.stderr) == [f"error: {out}: bad authentication tag: the image was "
                                     "not made with this key (or was changed after)"]
    out.write_bytes(_flip(out.read_bytes(), HEADER_SIZE + 5))
    r = hil("image", "show", str(out), "--json")
    assert r.returncode == 1 and "payload CRC mismatch" in r.stderr
    d = json.loads(r.stdout)
    assert (d["crc_ok"], d["tag_ok"], d["layout_ok"]) == (False, False, True)


def test_hil_image_build_winch_configuration_with_a_key(tmp_path) -> None:
    key = tmp_path / "k.key"
    key.write_text("22" * 32 + "\n")
    out = tmp_path / "w.img"
    r = hil("image", "build", "--target", "winch", "--cal",
            str(REPO / "firmware/winch/default_calibration.toml"), "--version", "0.0.1",
            "--out", str(out), "--key", str(key), "--kind", "configuration")
    assert r.returncode == 0, r.stderr
    img = parse_image(out.read_bytes(), PARAMS["winch"], bytes([0x22] * 32),
                      target="winch", kind="configuration")
    assert img.values == PARAMS["winch"].defaults() and len(out.read_bytes()) == 354


BUILD = ("image", "build", "--target", "etb", "--cal",
         str(REPO / "firmware/etb/default_calibration.toml"), "--version", "1.0.0")


@pytest.mark.parametrize("args,needle", [
    (("image", "build", "--target", "nope", "--cal", "x.toml", "--version", "1.0.0"),
     "unknown target 'nope'"),
    (("image", "build", "--target", "etb", "--cal", "missing.toml", "--version", "1.0.0"),
     "--cal missing.toml: no such calibration file"),
    ((*BUILD[:-1], "1.0"), "bad --version '1.0': MAJOR.MINOR.PATCH expected"),
    ((*BUILD[:-1], "1.0.x"), "bad --version"),
    ((*BUILD[:-1], "1.0.65536"), "bad --version"),
    ((*BUILD, "--key", "missing.key"), "--key missing.key: no such key file"),
    ((*BUILD, "--key", "{cal}"), "got 2 lines"),
    ((*BUILD, "--kind", "firmware"), "invalid choice: 'firmware'"),
    (("image", "build", "--target", "etb", "--cal", "{cal}", "--version", "1.0.0"),
     "duty_max=7 out of range"),
    (("image", "show", "missing.img"), "missing.img: no such image file"),
    (("image", "show", "{cal}"), "not an image: bad magic"),
    (("image", "show", "/dev/zero"), "/dev/zero: not a regular file"),
    (("image",), "the following arguments are required: COMMAND"),
])
def test_hil_image_bad_input_is_one_line_exit_2(tmp_path, args, needle) -> None:
    cal = tmp_path / "bad.toml"
    cal.write_text("duty_max = 7.0\nfriction_mode = \"off\"\n")
    args = tuple(a.replace("{cal}", str(cal)) for a in args)
    if args[:2] == ("image", "build"):
        args = (*args, "--out", str(tmp_path / "o.img"))
    r = hil(*args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not (tmp_path / "o.img").exists()


def test_a_truncated_image_file_is_bad_input(tmp_path) -> None:
    f = tmp_path / "t.img"
    f.write_bytes(_image()[:-1])
    r = hil("image", "show", str(f), "--key", str(DEV_KEY))
    assert r.returncode == 2 and error_lines(r.stderr) == [
        f"error: {f}: length mismatch: the header says 32 + 368 + 32 = 432 bytes, the image "
        "has 431"]


def test_an_image_id_belongs_to_one_target() -> None:
    from canlayer.image import register_target, target_name

    register_target("etb", 1)  # declared again, the same: nothing changes
    assert target_name(1) == "etb" and target_name(200) is None
    with pytest.raises(ImageError, match="taken by etb"):
        register_target("other", 1)
    with pytest.raises(ImageError, match="etb has id 1"):
        register_target("etb", 7)
    with pytest.raises(ImageError, match="1..255"):
        register_target("other", 256)
    assert TARGET_IDS == {"etb": 1, "winch": 2}
