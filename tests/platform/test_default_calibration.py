"""The default calibration of each ECU, kept in the repository as a commented TOML file
(``firmware/<target>/default_calibration.toml``), must be exactly what ``hil params <target>
--toml`` prints: a declaration changed without the file is caught here.

Regenerate both after changing a declaration (``firmware/<target>/calibration.py``)::

    for t in etb winch; do hil params $t --toml > firmware/$t/default_calibration.toml; done
"""

from __future__ import annotations

import pytest

from hil.calfile import read_calibration, to_toml
from hil.targets import get_target
from tests.clihelp import REPO, hil

TARGETS = ("etb", "winch")


def _file(target: str):
    return REPO / "firmware" / target / "default_calibration.toml"


@pytest.mark.parametrize("target", TARGETS)
def test_the_default_calibration_file_is_the_declarations(target) -> None:
    params = get_target(target).ecu.params
    assert _file(target).read_text(encoding="utf-8") == to_toml(params, target), (
        f"firmware/{target}/default_calibration.toml drifted from the declaration; "
        f"regenerate it: hil params {target} --toml > firmware/{target}/default_calibration.toml")
    values = read_calibration(_file(target), params)
    assert set(values) == set(params.names) and params.resolve(values) == params.defaults()


@pytest.mark.parametrize("target", TARGETS)
def test_hil_params_toml_prints_the_file(target) -> None:
    r = hil("params", target, "--toml")
    assert r.returncode == 0, r.stderr
    assert r.stdout == _file(target).read_text(encoding="utf-8")
