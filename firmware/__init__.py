"""The ECU firmware emulator: the platform part (``common/``, ``node.py``) and one package per
target (``etb/``)."""

import canlayer  # noqa: F401 - first: installs the width-checked mode when HIL_FXP_CHECK=1
