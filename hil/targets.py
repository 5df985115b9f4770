"""The target table: what ``hil run TARGET`` can run, and the one place a new target is added.

A target is an ECU (``firmware/<t>``: an :class:`~firmware.node.EcuDefinition`), a plant
(``plant_emulator/<t>``: a :class:`~plant_emulator.node.PlantDefinition`), a DBC (``dbc/<t>.dbc``)
and the bench-side pieces below (profiles, metrics, plot, target options), gathered in one
:class:`Target` (``hil/<t>/__init__.py``). The drivers, the runner and the CLI only use this
table and the node protocols; nothing else in the platform names a target.

Built-in targets are listed in ``BUILTIN``. More can be added without touching the platform:
``HIL_TARGETS=package.module[:ATTR],...`` names modules whose ``TARGET`` (or ``ATTR``) is a
:class:`Target`; child processes inherit the variable (the test suite runs a test-only target
that way).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from canlayer.dbc import BENCH_DBC, BusSpec, dbc_path
from firmware.node import EcuDefinition, EcuNode
from plant_emulator.faults import GENERIC_FAULTS
from plant_emulator.node import PlantDefinition
from plant_emulator.trace import Trace

TARGETS_ENV = "HIL_TARGETS"
BUILTIN = {"etb": "hil.etb", "winch": "hil.winch"}
# what a command runs when the user names no target (hil params, hil busload, a campaign
# scenario without one)
DEFAULT_TARGET = "etb"


class TargetError(ValueError):
    """Unknown or broken target (one line for the user)."""


@dataclass(frozen=True)
class TargetOption:
    """A target-specific ``hil run`` option that sets one calibration parameter, e.g. the
    throttle's ``--compensation stribeck`` is ``--set friction_mode=stribeck``."""

    name: str
    param: str
    choices: tuple[str, ...]
    default: str
    help: str


@dataclass(frozen=True)
class ProfileOption:
    """A number a target's profiles take besides name, length and seed, given on the command
    line as ``--NAME`` (e.g. the winch's JONSWAP sea state, ``--hs 2.5 --tp 9``). The target's
    ``make_profile`` receives the given ones as keyword arguments ``arg`` (None: not given,
    the profile's own default applies); the profile checks the value (``ProfileError``)."""

    name: str
    arg: str
    help: str


@dataclass(frozen=True)
class Experiments:
    """A target's identification experiments (``hil identify EXPERIMENT``): their names (each
    one unique across the targets), the module whose ``run_identify(name, icfg, progress)``
    runs them, one line of help, and the figures it writes beside ``identified.json``."""

    choices: tuple[str, ...]
    module: str
    help: str
    figures: tuple[str, ...] = ()


class Probe(Protocol):
    """What a probe attached to a run's ECU does: it is called after each ECU tick, outside
    the firmware's tick and its timing (``hil.run.drivers``), and closed when the ECU's loop
    ends."""

    def __call__(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class EcuProbe:
    """A target's record of its ECU's internals beside the frames (the bench reads the RAM,
    as a debugger would; the firmware is not changed for it): ``attach(node, rundir)`` builds
    the probe of a run's ECU (None: nothing to record for this calibration), which writes
    ``files`` into the run folder (removed before a run, like every result); ``metrics(rundir,
    values)`` reads them into ``metrics.json`` (``values``: the resolved calibration), with the
    same keys when there is nothing to read."""

    files: tuple[str, ...]
    attach: Callable[[EcuNode, Path], Probe | None]
    metrics: Callable[[Path, Mapping[str, Any]], dict]


@dataclass(frozen=True)
class Target:
    """Everything ``hil run`` needs about one target (see the module docstring).

    ``make_profile(name, duration_s, seed, **profile_args)`` and ``load_profile_csv(path,
    duration_s)`` give the
    per-tick setpoints (a sequence: ``len()`` ticks and ``[k]``; the throttle's generate
    themselves in chunks, so a run of any length holds one chunk); ``metrics(trace, values,
    states, plant)`` the target's metrics from the plant trace, the resolved calibration values,
    the state names and the resolved plant parameters (None for a plant that declares none);
    ``plot(trace, path, title, states, values)`` draws ``plot.png`` (``values``: the resolved
    calibration, e.g. the winch's set-point delay). The trace is a
    :class:`~plant_emulator.trace.Trace`: both read it with ``trace.chunks(columns)``, so that
    the runner's memory does not grow with the run's length (``trace[name]``, a whole column,
    is for tests and tools). ``probe``: what the run records from the ECU's RAM beside the
    frames (:class:`EcuProbe`; None: nothing). ``identify``: its identification
    experiments (:class:`Experiments`); ``commands``: its own ``hil`` commands.
    """

    name: str
    description: str
    ecu: EcuDefinition
    plant: PlantDefinition
    profiles: tuple[str, ...]
    default_profile: str
    csv_header: str
    make_profile: Callable[[str, float, int], Sequence[float]]
    load_profile_csv: Callable[[str, float], Sequence[float]]
    metrics: Callable[[Trace, Mapping[str, Any], Mapping[str, int], Mapping[str, Any] | None],
                      dict]
    plot: Callable[[Trace, Path, str, Mapping[str, int], Mapping[str, Any]], None]
    key_metrics: tuple[str, ...] = ()
    options: tuple[TargetOption, ...] = field(default_factory=tuple)
    profile_options: tuple[ProfileOption, ...] = field(default_factory=tuple)
    probe: EcuProbe | None = None
    identify: Experiments | None = None
    # modules of the target's own commands (``add_parser(sub, targets)`` each, as hil.cli's)
    commands: tuple[str, ...] = ()
    # heavy modules the command line imports before it starts anything (with signals held)
    startup_modules: tuple[str, ...] = ()
    # the module of its ``hil bench`` parts (``PARTS``, ``OPTIONS``: hil.bench.benchmark)
    bench: str | None = None

    def option_values(self, values: Mapping[str, Any]) -> dict[str, str]:
        """What each target option is in the resolved calibration ``values`` (an explicit
        ``--set`` of its parameter included), e.g. ``{"compensation": "coulomb"}``."""
        return {o.name: o.choices[int(values[o.param])] for o in self.options}

    @property
    def result_files(self) -> tuple[str, ...]:
        """The run folder's files of this target beyond the platform's (its probe's)."""
        return self.probe.files if self.probe is not None else ()

    def dbc_paths(self, sharing: Sequence[Target] = ()) -> list[Path]:
        """The DBC files of the bus: this target's, those of the targets ``sharing`` it (``hil
        run etb+winch``) and the bench's."""
        own = [dbc_path(f) for t in (self, *sharing) for f in t.ecu.dbc_files]
        return list(dict.fromkeys(own)) + [dbc_path(BENCH_DBC)]

    def bus_spec(self, sharing: Sequence[Target] = ()) -> BusSpec:
        return BusSpec(self.dbc_paths(sharing))

    @property
    def fault_kinds(self) -> dict[str, str | None]:
        return {**GENERIC_FAULTS, **self.plant.fault_kinds}


def _load(ref: str) -> Target:
    module_name, _, attr = ref.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise TargetError(f"cannot import target module {module_name!r}: {exc}") from None
    target = getattr(module, attr or "TARGET", None)
    if not isinstance(target, Target):
        raise TargetError(f"{ref}: no Target named {attr or 'TARGET'}")
    return target


def registry() -> dict[str, Target]:
    """Every target: the built-in ones and those named by ``$HIL_TARGETS``."""
    out: dict[str, Target] = {}
    refs = list(BUILTIN.values())
    refs += [r.strip() for r in os.environ.get(TARGETS_ENV, "").split(",") if r.strip()]
    for ref in refs:
        t = _load(ref)
        out[t.name] = t
    return out


def get_target(name: str) -> Target:
    targets = registry()
    if name not in targets:
        raise TargetError(f"unknown target {name!r} (available: {', '.join(sorted(targets))})")
    return targets[name]
