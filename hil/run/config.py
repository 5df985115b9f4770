"""A run's configuration (``run_config.json``) and its validation before any process starts.

Everything a user can get wrong (target, profile, CSV, DBC, transport, ``--set``, ``--fault``,
target options, the calibration and plant files' values) is checked by :func:`validate` and
reported as one :class:`RunError` line.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from canlayer.dbc import BusSpec, DbcError
from canlayer.image import DEV_KEY_PATH, ImageError, load_key
from canlayer.timebase import TICK_S
from canlayer.transport import resolve_transport
from firmware.common.secoc_cal import SecOcCal, secoc_cal
from hil.errors import RunError
from hil.run.rt import RT_MODES
from hil.targets import DEFAULT_TARGET, Target, TargetError, get_target
from plant_emulator.faults import Fault, parse_fault

MODES = ("lockstep", "realtime")
MAX_DURATION_S = 24 * 3600



@dataclass
class RunConfig:
    target: str = DEFAULT_TARGET
    profile: str | None = None
    profile_csv: str | None = None
    duration_s: float = 2.0
    mode: str = "lockstep"
    transport: str = "auto"
    channel: str | None = None
    seed: int = 0
    options: dict[str, str] = field(default_factory=dict)  # target options, e.g. compensation
    profile_args: dict[str, float] = field(default_factory=dict)  # e.g. the winch's hs_m, tp_s
    sets: dict[str, Any] = field(default_factory=dict)
    cal: dict[str, Any] = field(default_factory=dict)  # a calibration file's values (--cal)
    cal_file: str | None = None  # where they came from
    plant: dict[str, Any] = field(default_factory=dict)  # a plant file's values (--plant)
    plant_file: str | None = None  # where they came from
    faults: list[str] = field(default_factory=list)
    out: str = "out/run"
    interface: str = ""  # resolved python-can interface
    plot: bool = True
    share_bus: bool = False  # join a channel that has other members or traffic (asked for)
    bus_note: str | None = None  # e.g. "transmitting on the physical bus ..."
    rt: str = "auto"  # realtime mode: real-time means where permitted (hil.run.rt); "off": none
    # a member of a run of several targets on one bus (``hil run etb+winch``, hil.run.system): the
    # other members, whose DBCs make up the bus with this target's
    bus_targets: list[str] = field(default_factory=list)
    # CAN FD: every frame with bit-rate switch, the data phase at this rate (None: classic CAN)
    fd_data_bitrate: int | None = None
    # the ECUs' non-volatile memory: NVM/<target>/ (firmware.boot; None: OUT/nvm); an ECU boots
    # the newest valid image there, else the calibration above, and UDS flashes into it
    nvm: str | None = None
    key_file: str | None = None  # the project key (images, seed/key); None: keys/dev.key
    downgrades: bool = False  # the ECU accepts an image older than its active one
    # lockstep: the bench's flash tool downloads this image at a simulated time ("FILE@S")
    flash: str | None = None

    @property
    def fd(self) -> bool:
        return self.fd_data_bitrate is not None

    @property
    def rt_wanted(self) -> bool:
        """The node processes apply the real-time means (realtime mode, not switched off)."""
        return self.rt == "auto" and not self.lockstep

    def save(self, rundir: Path) -> None:
        (rundir / "run_config.json").write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, rundir: Path) -> RunConfig:
        return cls(**json.loads((rundir / "run_config.json").read_text()))

    @property
    def lockstep(self) -> bool:
        return self.mode == "lockstep"

    def get_target(self) -> Target:
        return get_target(self.target)

    def bus_spec(self) -> BusSpec:
        """The run's bus: the target's DBCs (and those of the targets sharing the bus), secured
        (SecOC, ``canlayer.secoc``) when the ECU's start calibration turns it on."""
        spec = self.get_target().bus_spec([get_target(t) for t in self.bus_targets])
        secoc = self.secoc()
        return spec.secured(self.key(), secoc.key_id) if secoc.enabled else spec

    def secoc(self) -> SecOcCal:
        """The SecOC setting of the ECU's start calibration (``--cal``, ``--set``)."""
        t = self.get_target()
        return secoc_cal(t.ecu.params.resolve(self.calibration_overrides(t)))

    def calibration_overrides(self, target: Target | None = None) -> dict[str, Any]:
        """The calibration file's values, the target options (one given on the command line
        over the file; a default only where the file is silent), then the ``--set`` values."""
        t = target or self.get_target()
        ov = dict(self.cal)
        for opt in t.options:
            if opt.name in self.options:
                ov[opt.param] = self.options[opt.name]
            else:
                ov.setdefault(opt.param, opt.default)
        ov.update(self.sets)
        return ov

    def nvm_dir(self, target: Target | None = None) -> str:
        """The ECU's NVM directory (banks and boot record)."""
        root = Path(self.nvm) if self.nvm is not None else Path(self.out) / "nvm"
        return str(root / (target or self.get_target()).name)

    def key(self) -> bytes:
        """The project key the ECU checks images and seed/key with (RunError: unreadable)."""
        try:
            return load_key(self.key_file or DEV_KEY_PATH)
        except ImageError as exc:
            raise RunError(f"--key {exc}" if self.key_file else str(exc)) from None

    def flash_at(self) -> tuple[str, float] | None:
        """``--flash FILE@S`` as ``(FILE, S)`` (RunError: malformed)."""
        if self.flash is None:
            return None
        path, sep, at = self.flash.rpartition("@")
        try:
            at_s = float(at)
        except ValueError:
            at_s = math.nan
        if not sep or not path or not math.isfinite(at_s) or at_s < 0:
            raise RunError(f"bad --flash {self.flash!r}: IMAGE@SECONDS expected "
                           "(out/etb.img@5: the image, the simulated time to start)")
        return path, at_s

    def plant_values(self, target: Target | None = None) -> dict[str, Any] | None:
        """The plant's resolved parameter values (the defaults under the plant file's);
        None for a target whose plant declares none."""
        return (target or self.get_target()).plant.resolve_plant(self.plant)

    def parsed_faults(self, target: Target | None = None) -> list[Fault]:
        kinds = (target or self.get_target()).fault_kinds
        return [parse_fault(f, kinds) for f in self.faults]


FD_DATA_MBIT_S = (1.0, 8.0)  # the data phase's bit rates CAN FD controllers offer


def fd_bitrate(mbit_s: float) -> int | None:
    """``--can-fd MBIT_S``: the data phase's bit rate (None: 0, classic CAN)."""
    lo, hi = FD_DATA_MBIT_S
    if mbit_s == 0:
        return None
    if not (math.isfinite(mbit_s) and lo <= mbit_s <= hi):
        raise RunError(f"bad --can-fd {mbit_s!r}: a data phase of {lo:g} to {hi:g} Mbit/s "
                       "expected (0: classic CAN)")
    return round(mbit_s * 1e6)


def unique_channel() -> str:
    """A channel of this run's own: two runs never share a bus unless asked to."""
    return f"hil-{os.getpid()}"


def n_ticks(cfg: RunConfig) -> int:
    """The run's length in base ticks (the profile has one setpoint per tick)."""
    return round(cfg.duration_s / TICK_S)


def parse_sets(items: list[str]) -> dict[str, str]:
    """``--set NAME=VALUE`` items as ``{NAME: VALUE}`` text: the calibration's typed parser
    decides what a value means (``friction_mode=coulomb``, ``pos_i_enable=off``, ``1e3``)."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise RunError(f"bad --set {item!r}: expected NAME=VALUE")
        out[name.strip()] = value.strip()
    return out


def setpoints_for(cfg: RunConfig, target: Target) -> Sequence[float]:
    """The run's per-tick setpoints (the plant child rebuilds them from the config)."""
    if cfg.profile_csv:
        return target.load_profile_csv(cfg.profile_csv, cfg.duration_s)
    if cfg.profile not in target.profiles:
        raise RunError(f"unknown profile {cfg.profile!r} (choose from "
                       f"{', '.join(target.profiles)} or use --profile-csv)")
    return target.make_profile(cfg.profile, cfg.duration_s, cfg.seed, **cfg.profile_args)


def validate(cfg: RunConfig) -> tuple[Target, Sequence[float], BusSpec]:
    """Check everything before a process starts; returns the target, setpoints and bus."""
    try:
        target = cfg.get_target()
    except TargetError as exc:
        raise RunError(str(exc)) from None
    if cfg.mode not in MODES:
        raise RunError(f"unknown mode {cfg.mode!r} (choose from {', '.join(MODES)})")
    if cfg.rt not in RT_MODES:
        raise RunError(f"unknown --rt {cfg.rt!r} (choose from {', '.join(RT_MODES)})")
    for opt in target.options:
        value = cfg.options.get(opt.name, opt.default)
        if value not in opt.choices:
            raise RunError(f"unknown {opt.name} {value!r} (choose from {', '.join(opt.choices)})")
    unknown = set(cfg.options) - {o.name for o in target.options}
    if unknown:
        raise RunError(f"target {target.name} has no option {sorted(unknown)[0]!r}")
    unknown = set(cfg.profile_args) - {o.arg for o in target.profile_options}
    if unknown:
        raise RunError(f"target {target.name}'s profiles take no {sorted(unknown)[0]!r}")
    if cfg.profile_args and cfg.profile_csv:
        given = [f"--{o.name}" for o in target.profile_options if o.arg in cfg.profile_args]
        raise RunError(f"{', '.join(given)} shape a built-in profile, not --profile-csv")
    if not (cfg.duration_s > 0) or cfg.duration_s > MAX_DURATION_S:
        raise RunError(f"bad --duration {cfg.duration_s!r}: seconds > 0 and at most "
                       f"{MAX_DURATION_S} expected")
    if n_ticks(cfg) < 1:
        raise RunError(f"bad --duration {cfg.duration_s!r}: at least one tick "
                       f"({TICK_S * 1000:g} ms) expected")
    if cfg.fd_data_bitrate is not None and not 1_000_000 <= cfg.fd_data_bitrate <= 8_000_000:
        raise RunError(f"bad --can-fd {cfg.fd_data_bitrate / 1e6:g}: a data phase of 1 to 8 "
                       "Mbit/s expected (0: classic CAN)")
    if cfg.seed < 0:
        raise RunError(f"bad --seed {cfg.seed}: an integer >= 0 expected")
    if not cfg.out.strip():
        raise RunError("bad --out '': an output directory expected")
    cfg.key()
    _check_flash(cfg, target)
    try:
        secoc = cfg.secoc()
    except ValueError as exc:  # CalibrationError
        raise RunError(str(exc)) from None
    if secoc.enabled and not cfg.fd:
        raise RunError("--set secoc=on needs CAN FD (--can-fd MBIT_S, e.g. --can-fd 2): the "
                       "secured frames are 16 bytes")
    if cfg.profile is None and not cfg.profile_csv:
        cfg.profile = target.default_profile
    try:
        setpoints = setpoints_for(cfg, target)
        faults = cfg.parsed_faults(target)
        spec = cfg.bus_spec()
        choice = resolve_transport(cfg.transport, cfg.channel)
        _dry_build(cfg, target, spec, setpoints, faults)
    # ProfileError, CalibrationError, FaultError and TransportError are ValueErrors
    except (ValueError, DbcError) as exc:
        raise RunError(str(exc)) from None
    end_ms = round(cfg.duration_s * 1000)
    for text, fault in zip(cfg.faults, faults, strict=True):
        if fault.at_ms >= end_ms:
            raise RunError(f"--fault {text!r} is at or after the run's end "
                           f"({cfg.duration_s:g} s): it would never happen")
    cfg.interface = choice.interface
    cfg.channel = choice.channel or unique_channel()
    cfg.bus_note = choice.note
    return target, setpoints, spec


def _check_flash(cfg: RunConfig, target: Target) -> None:
    """``--flash``: lockstep only, a readable image of this target, inside the run."""
    spec = cfg.flash_at()
    if spec is None:
        return
    if not cfg.lockstep:
        raise RunError("--flash is for lockstep runs (a realtime run: `hil flash` while it runs)")
    from hil.tester.flash import load_image

    load_image(target.name, spec[0])
    if spec[1] >= cfg.duration_s:
        raise RunError(f"--flash at {spec[1]:g} s is at or after the run's end "
                       f"({cfg.duration_s:g} s)")


def _dry_build(cfg: RunConfig, target: Target, spec: BusSpec, setpoints: Sequence[float],
               faults: Sequence[Fault]) -> None:
    """Build both nodes once, as the children will: a DBC that lacks a message the target's
    firmware or bench uses is refused here, not in a child after the run started."""
    from firmware.node import make_ecu
    from plant_emulator.node import PlantNode

    try:
        make_ecu(target.ecu, spec, cfg.calibration_overrides(target))
        bench = target.plant.build_bench(spec, setpoints, cfg.seed, cfg.plant)
        PlantNode(target.plant, spec, bench, setpoints, list(faults), cfg.lockstep)
    except KeyError as exc:
        raise RunError(f"the DBC files ({', '.join(p.name for p in spec.paths)}) have no "
                       f"message {exc.args[0]!r}, which target {target.name} uses") from None
