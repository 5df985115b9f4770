"""``hil``: the bench's command line. One module per command in this package (``hil run``,
``hil identify``, ``hil image``, ``hil flash``, ``hil diag``, ``hil ecu``, ``hil log``,
``hil campaign``, ``hil replay``, ``hil bench``, ``hil busload``, ``hil params``,
``hil plant-params``), each with ``add_parser(sub, targets)`` that sets its ``func``; a
target's own commands come from its room (``Target.commands``: ``hil bound``,
``hil characterize``, ``hil plot-compare``).

User errors print one ``error: ...`` line and exit with status 2, never a traceback.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys

from hil.cli.common import Parser

DESCRIPTION = ("A hardware-in-the-loop bench: an ECU firmware emulator and a plant emulator "
               "on CAN. `hil COMMAND -h` describes a command. Bad input prints one error "
               "line and exits with status 2.")
# the commands, in the order ``hil -h`` lists them (the targets' own follow)
COMMANDS = ("run", "identify", "image", "flash", "diag", "ecu", "log", "campaign", "replay",
            "bench", "busload", "params")


def _interrupt(signum, frame):  # type: ignore[no-untyped-def]
    raise KeyboardInterrupt  # SIGTERM before a run has its own handlers: the same as Ctrl-C


STARTUP_MODULES = ("hil.targets", "hil.run.config", "hil.run.runner", "hil.calfile",
                   "hil.run.experiment", "hil.run.system", "hil.tester.image", "hil.tester.diag",
                   "hil.tester.flash")



def _import_startup_modules() -> None:
    """Import :data:`STARTUP_MODULES` with SIGINT and SIGTERM held, and deliver a signal that
    came meanwhile once they are in (it then raises the KeyboardInterrupt :func:`main`
    handles). Why: a KeyboardInterrupt raised while C code runs an import can come out as
    another exception: CPython turned one inside ssl's ``from _ssl import RAND_egd`` (an
    ImportError on its way) into ``TypeError: expected a message argument``, a traceback
    instead of exit status 130. No child exists yet, so none inherits the held mask."""
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        for name in STARTUP_MODULES:
            importlib.import_module(name)
        from hil.targets import TargetError, registry

        try:
            targets = registry()  # imports the target modules ($HIL_TARGETS too)
        except TargetError:
            return  # said again, in one line, by _main
        for t in targets.values():
            for name in t.startup_modules:
                importlib.import_module(name)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)



def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 done; 1 the run started but failed; 2 bad input; 130 interrupted
    (SIGINT or SIGTERM, at any moment from here on: before this line runs, while the Python
    interpreter itself starts, Python's own defaults apply)."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        _import_startup_modules()
        status = _main(argv)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        status = 130
    if status == 130:
        _ignore_signals()
    return status



def entry() -> None:
    """The ``hil`` command (and ``python -m hil.cli``): :func:`main`, then exit with its status.

    Interrupted (130), it leaves with ``os._exit`` once its output is flushed (everything was
    stopped and cleaned up by then). Why: a KeyboardInterrupt that lands while C code runs
    Python source through ``PyRun_*`` (some imports do) sets CPython's "unhandled
    KeyboardInterrupt" flag even when our handler catches it, and a normal exit then kills the
    process with SIGINT (status -2 instead of 130); seen about once in 20 signals at start-up."""
    status = main()
    if status == 130:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(130)
    sys.exit(status)



def _ignore_signals() -> None:
    """Interrupted and about to exit 130: a second Ctrl-C (or a signal still on its way) must
    not turn the exit status into death by signal. Python puts the default action back on
    handled signals when it finalises; an ignored signal stays ignored."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)



def _main(argv: list[str] | None) -> int:
    from hil.targets import TargetError, registry  # an interrupt here goes to main()

    try:
        targets = registry()
    except TargetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    parser = Parser(prog="hil", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="cmd", required=True, parser_class=Parser)
    modules = [f"hil.cli.{name}" for name in COMMANDS]
    modules += [m for t in targets.values() for m in t.commands]
    for name in modules:
        importlib.import_module(name).add_parser(sub, targets)
    args = parser.parse_args(argv)
    try:
        return args.func(args, targets)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `hil params | head`
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - user-facing: one line, no traceback
        from canlayer.dbc import DbcError
        from hil.errors import RunError

        if isinstance(exc, RunError | DbcError):
            print(f"error: {exc}", file=sys.stderr)
            return getattr(exc, "exit_status", 2)
        raise
