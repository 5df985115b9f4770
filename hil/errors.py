"""The bench's user-facing failures, at the bottom of ``hil``: every room raises these, the
command line prints one ``error:`` line and exits with the failure's status."""

from __future__ import annotations


class RunError(Exception):
    """A user-facing failure: printed as one ``error:`` line; exit status ``exit_status`` (2:
    bad input; the subclasses below use 1 for a failed run, 130 for an interrupted one)."""

    exit_status = 2


class RunFailed(RunError):
    """The run started but did not complete as a clean run (exit status 1)."""

    exit_status = 1


class RunInterrupted(RunError):
    """Ctrl-C or SIGTERM stopped the run (exit status 130)."""

    exit_status = 130
