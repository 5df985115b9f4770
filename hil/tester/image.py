"""``hil image build`` and ``hil image show``: calibration images (``canlayer.image``) from a
calibration file, and what an image holds.

    hil image build --target etb --cal firmware/etb/default_calibration.toml \\
        --version 1.0.0 --out out/etb-1.0.0.img
    hil image show out/etb-1.0.0.img [--json]

Both take ``--key FILE`` (default: the repository's development key ``keys/dev.key``). Bad
input (unknown target, unreadable or bad calibration or key file, a bad version, an ``--out``
that cannot be written, a file that is no image at all) is one ``RunError`` line, exit 2.
``show`` exits 1 when the image decodes but a check fails (layout, CRC, tag, a value the
declaration refuses); it still prints everything it could decode.
"""

from __future__ import annotations

import json
import os
import re
import stat
import sys
from pathlib import Path
from typing import Any

from canlayer.image import (
    DEV_KEY_PATH,
    HEADER_SIZE,
    IMAGE_KINDS,
    MAX_IMAGE_SIZE,
    TAG_SIZE,
    TARGET_IDS,
    VERSION_MAX,
    Image,
    ImageError,
    build_image,
    layout,
    load_key,
    parse_image,
    read_header,
)
from canlayer.params import CalibrationError, ParamSet, fmt_number
from hil.calfile import read_calibration
from hil.errors import RunError
from hil.targets import Target, TargetError, get_target

_VERSION = re.compile(r"([0-9]{1,5})\.([0-9]{1,5})\.([0-9]{1,5})", re.ASCII)


class ImageCheckFailed(RunError):
    """``hil image show``: the image decoded but a check failed (exit 1)."""

    exit_status = 1


def parse_version(text: str) -> tuple[int, int, int]:
    """``"1.2.3"`` -> ``(1, 2, 3)``; each part 0..65535 (RunError otherwise)."""
    m = _VERSION.fullmatch(text.strip())
    if m is None or any(int(x) > VERSION_MAX for x in m.groups()):
        raise RunError(f"bad --version {text!r}: MAJOR.MINOR.PATCH expected, each 0..{VERSION_MAX}")
    major, minor, patch = (int(x) for x in m.groups())
    return major, minor, patch


def image_target(name: str) -> Target:
    """The target of ``--target``: known to the registry and given an image id."""
    try:
        t = get_target(name)
    except TargetError as exc:
        raise RunError(str(exc)) from None
    if name not in TARGET_IDS:
        raise RunError(f"target {name} has no image id (its EcuDefinition's image_id; "
                       f"targets with images: {', '.join(TARGET_IDS)})")
    return t


def declaration(target: Target, kind: str) -> ParamSet:
    """The declaration an image of ``kind`` holds. Both kinds hold the ECU's calibration
    declaration today (no target declares a separate application configuration yet); the
    header's kind and the layout id keep them apart once one does."""
    if kind not in IMAGE_KINDS:
        raise RunError(f"unknown image kind {kind!r} (known: {', '.join(IMAGE_KINDS)})")
    return target.ecu.params


def key_from(path: str | None) -> bytes:
    try:
        return load_key(DEV_KEY_PATH if path is None else Path(path))
    except ImageError as exc:
        raise RunError(f"--key {exc}" if path is not None else str(exc)) from None


def read_image_file(path: Path) -> bytes:
    """The bytes of an image file, read bounded (at most ``MAX_IMAGE_SIZE`` + 1: a larger file
    is refused without reading it all; a FIFO or a device is refused)."""
    try:
        with open(path, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise RunError(f"{path}: not a regular file")
            data = fh.read(MAX_IMAGE_SIZE + 1)
    except FileNotFoundError:
        raise RunError(f"{path}: no such image file") from None
    except IsADirectoryError:
        raise RunError(f"{path}: is a directory, not an image file") from None
    except OSError as exc:
        raise RunError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    if len(data) > MAX_IMAGE_SIZE:
        raise RunError(f"{path}: image too large: more than {MAX_IMAGE_SIZE} bytes")
    return data


def _write_atomically(out: Path, data: bytes) -> None:
    """Write ``out`` whole or not at all (a temporary file beside it, then a rename)."""
    if not str(out).strip():
        raise RunError("bad --out '': an image file name expected")
    if out.is_dir():
        raise RunError(f"bad --out {out}: is a directory")
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise RunError(f"cannot write --out {out}: {exc.strerror or exc}") from None


def build(target_name: str, cal: str, version: str, out: str, key: str | None = None,
          kind: str = "calibration") -> dict[str, Any]:
    """``hil image build``: the image of the calibration file ``cal`` written to ``out``.

    The file's values are resolved against the declaration (ranges, types, rules) and built
    into the firmware's integer calibration, so that a value the ECU would refuse (also one
    only the derived build refuses, e.g. a filter too slow for its Q format) never gets into
    an image. Returns a summary (what ``show`` reports of the header)."""
    t = image_target(target_name)
    params = declaration(t, kind)
    ver = parse_version(version)
    k = key_from(key)
    try:
        values = read_calibration(Path(cal), params)
        blob = build_image(params, target_name, values, ver, k, kind=kind)
        # what the ECU will do with it: decode, then build its integer calibration
        t.ecu.build_calibration(parse_image(blob, params, k).values)
    except CalibrationError as exc:
        text = str(exc)
        raise RunError(f"--cal {text}" if text.startswith(cal)
                       else f"--cal {cal}: {text}") from None
    except ImageError as exc:
        raise RunError(str(exc)) from None
    _write_atomically(Path(out), blob)
    h = read_header(blob)
    return {"out": out, "target": target_name, "kind": kind, "version": h.version_text,
            "size": len(blob), "layout_id": f"0x{h.layout_id:08x}",
            "payload_crc": f"0x{h.payload_crc:08x}"}


def _value_text(params: ParamSet, name: str, value: float | int) -> str:
    p = params[name]
    if p.kind == "enum":
        return p.choices[int(value)] if 0 <= int(value) < len(p.choices) else f"#{int(value)}"
    if p.kind == "bool":
        return "true" if value == 1 else "false" if value == 0 else f"#{int(value)}"
    return fmt_number(value)


def inspect(path: str, key: str | None = None) -> tuple[dict[str, Any], Image]:
    """``hil image show``: the decoded image as a JSON-ready dict (and the ``Image``).

    A file that is no image (short, bad magic, unknown format version, header checksum,
    length, unknown target or kind) raises ``RunError``; the other checks are reported."""
    blob = read_image_file(Path(path))
    try:
        h = read_header(blob)
    except ImageError as exc:
        raise RunError(f"{path}: {exc}") from None
    t = image_target(h.target)
    params = declaration(t, h.kind)
    img = parse_image(blob, params, key_from(key), strict=False)
    rows = []
    if img.values is not None and img.raw is not None:
        lay = {e.name: e for e in layout(params).entries}
        for p in params:
            v = img.values[p.name]
            rows.append({"name": p.name, "kind": p.kind, "value": v,
                         "text": _value_text(params, p.name, v), "unit": p.unit,
                         "raw": img.raw[p.name], "offset": HEADER_SIZE + lay[p.name].offset,
                         "group": p.group})
    d = {
        "file": path, "size": img.size, "format_version": h.format_version,
        "target": h.target, "target_id": h.target_id, "kind": h.kind, "kind_id": h.kind_id,
        "version": h.version_text, "param_count": h.param_count,
        "layout_id": f"0x{h.layout_id:08x}",
        "declaration_layout_id": f"0x{img.expected_layout_id:08x}", "layout_ok": img.layout_ok,
        "payload_length": h.payload_length, "payload_crc": f"0x{h.payload_crc:08x}",
        "crc_ok": img.crc_ok, "header_crc": f"0x{h.header_crc:08x}", "tag_size": TAG_SIZE,
        "tag_ok": img.tag_ok, "values_ok": img.values_ok, "ok": img.ok,
        "errors": list(img.errors), "parameters": rows,
    }
    return d, img


def _status(ok: bool | None, bad: str) -> str:
    return "not checked" if ok is None else "ok" if ok else f"BAD ({bad})"


def format_show(d: dict[str, Any]) -> str:
    lines = [
        f"{d['file']}: {d['target']} {d['kind']} image, version {d['version']}, "
        f"{d['size']} bytes",
        f"  format version   {d['format_version']}",
        f"  target           {d['target']} (id {d['target_id']})",
        f"  kind             {d['kind']} (id {d['kind_id']})",
        f"  layout id        {d['layout_id']}: "
        + ("ok" if d["layout_ok"] else f"BAD (the declaration's is "
                                       f"{d['declaration_layout_id']})"),
        f"  parameters       {d['param_count']} in {d['payload_length']} bytes",
        f"  payload CRC      {d['payload_crc']}: {_status(d['crc_ok'], 'mismatch')}",
        f"  header CRC       {d['header_crc']}: ok",
        f"  tag              HMAC-SHA256: {_status(d['tag_ok'], 'not made with this key')}",
    ]
    rows = d["parameters"]
    if rows:
        wn = max(len(r["name"]) for r in rows)
        wv = max(len(r["text"]) for r in rows)
        lines += ["", f"  {'name':{wn}s}  {'value':>{wv}s}  unit"]
        lines += [f"  {r['name']:{wn}s}  {r['text']:>{wv}s}  "
                  f"{'' if r['unit'] in ('', '-') else r['unit']}".rstrip() for r in rows]
    elif not d["layout_ok"]:
        lines += ["", "  (parameters not decoded: the layout is not the declaration's)"]
    if d["errors"]:
        lines += [""] + [f"  {e}" for e in d["errors"]]
    return "\n".join(lines) + "\n"


def cmd_build(args: Any) -> int:
    s = build(args.target, args.cal, args.version, args.out, args.key, args.kind)
    print(f"wrote {s['out']}: {s['target']} {s['kind']} image, version {s['version']}, "
          f"{s['size']} bytes, layout {s['layout_id']}, payload CRC {s['payload_crc']}")
    return 0


def cmd_show(args: Any) -> int:
    d, img = inspect(args.file, args.key)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        sys.stdout.write(format_show(d))
    sys.stdout.flush()
    if not img.ok:
        raise ImageCheckFailed(f"{args.file}: {img.errors[0]}")
    return 0
