"""Calibration files and plant files: TOML files whose keys are the names ``hil params`` (the
ECU's calibration) or ``hil plant-params`` (the plant's physical parameters) lists.

    hil params etb --toml > my.toml          # the full default calibration, units in comments
    hil run etb --cal my.toml --set pos_kp=2  # run with it; --set still overrides single values
    hil plant-params etb --toml > body.toml  # the full default plant, units in comments
    hil run etb --plant body.toml            # run another throttle body

A file may hold any subset of the parameters; the others keep their defaults. Precedence, low to
high: defaults, the file, a target option given on the command line (``--compensation``), ``--set``.
Values are TOML's own types, checked against the declaration (``canlayer.params``): a
real parameter takes a TOML float or integer, an integer one an integer, a flag ``true`` /
``false``, an enum its label as a string. Anything else (an unknown key, a string for a number,
a table, a value out of range) is refused with one line naming the file and the key.

This is the one format a calibration travels in: the identification commands and the flash
images of later issues read and write it. A plant file is the same format over the plant's
declaration (``what="plant"``; the file's values are resolved with the plant's own rules).
"""

from __future__ import annotations

import textwrap
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from canlayer.params import CalibrationError, Param, ParamSet

# TOML types a parameter kind accepts (bool is an int in Python: checked first)
_ACCEPTS = {"real": (int, float), "int": (int,), "bool": (bool,), "enum": (str,)}
_KIND_WORDS = {"real": "a number", "int": "an integer", "bool": "true or false",
               "enum": "a label in quotes"}


def toml_value(p: Param, value: Any) -> str:
    """A resolved value (flags 0/1, enums their index) as a TOML value."""
    if p.kind == "bool":
        return "true" if value else "false"
    if p.kind == "enum":
        return f'"{p.choices[int(value)]}"'
    if p.kind == "int":
        return str(int(value))
    return repr(float(value))  # exact round trip; 1e-05 and 2.5e+16 are TOML floats too


#: what a file holds -> (its first comment line, the command that lists its keys)
KINDS = {
    "calibration": ("Calibration of the {target} ECU: `hil run {target} --cal FILE`.",
                    "hil params"),
    "plant": ("Plant parameters of the {target} target: `hil run {target} --plant FILE`.",
              "hil plant-params"),
}


def to_toml(params: ParamSet, target: str, values: Mapping[str, Any] | None = None,
            what: str = "calibration") -> str:
    """The whole calibration (``what="plant"``: plant file) of ``target`` (``values``,
    default: the defaults) as commented TOML, grouped as ``hil params`` lists it."""
    vals = params.defaults() if values is None else dict(values)
    title, lister = KINDS[what]
    out = ["# " + title.format(target=target),
           f"# Keys are the names `{lister}` lists; each comment gives the unit, the range",
           "# and the meaning. A file may hold any subset; the others keep their defaults.", ""]
    for group in params.groups():
        out.append(f"# ---- {group}")
        for p in params:
            if p.group != group:
                continue
            unit = "" if p.unit in ("", "-") else f"{p.unit}, "
            out.append(f"# {unit}{p.range_text()}")
            out += [f"# {ln}" for ln in textwrap.wrap(" ".join(p.doc.split()), 94)]
            out.append(f"{p.name} = {toml_value(p, vals[p.name])}")
        out.append("")
    return "\n".join(out)


def read_calibration(path: Path, params: ParamSet, what: str = "calibration") -> dict[str, Any]:
    """The file's values, checked one by one (``CalibrationError``: one line naming the file
    and the key); the caller merges them under ``--set`` and resolves the rules. ``what``
    names the kind of file in the messages (``"plant"``: a plant file)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such {what} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read it: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not a TOML file: {exc}") from None
    out: dict[str, Any] = {}
    for key, raw in data.items():
        try:
            p = params.lookup(key)
            if not isinstance(raw, _ACCEPTS[p.kind]) or (p.kind != "bool"
                                                        and isinstance(raw, bool)):
                shown = "a table" if isinstance(raw, dict) else repr(raw)
                raise CalibrationError(f"{key} takes {_KIND_WORDS[p.kind]}, got {shown}")
            p.parse(raw)
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc}") from None
        out[key] = raw
    return out


def cal_option(path: str | None, target: Any) -> dict[str, Any]:
    """``--cal FILE`` of a command for ``target`` (a ``hil.targets`` Target): the file's values,
    {} without one (RunError naming the option: a missing, malformed or refused file)."""
    from hil.errors import RunError

    if path is None:
        return {}
    try:
        return read_calibration(Path(path), target.ecu.params)
    except CalibrationError as exc:
        raise RunError(f"--cal {exc}") from None


def plant_option(path: str | None, target: Any) -> dict[str, Any]:
    """``--plant FILE``: the plant file's values, checked one by one and then by the plant's
    cross rules (RunError naming the option and the file); {} without one."""
    from hil.errors import RunError

    if path is None:
        return {}
    try:
        plant = read_calibration(Path(path), target.plant.params, what="plant")
    except CalibrationError as exc:
        raise RunError(f"--plant {exc}") from None
    try:
        target.plant.resolve_plant(plant)
    except CalibrationError as exc:
        raise RunError(f"--plant {path}: {exc}") from None
    return plant
