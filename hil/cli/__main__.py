"""``python -m hil.cli``: the ``hil`` command."""

from hil.cli import entry

entry()
