"""The SecOC calibration every ECU target shares (``canlayer.secoc``), declared once here and
appended to each target's declaration, so that an image switches authenticated frames on and
provisions the key generation like any calibration value.

The key itself is never a calibration value (a calibration file is readable text): each ECU
derives its 16-byte key at boot from the project key (the one its images are tagged with) and
``secoc_key_id`` (``canlayer.secoc.derive_key``); flashing an image with a new key id rotates the
key. Both take effect at the ECU's boot, as any calibration (``firmware.node``).

Offline code (calibration build).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from canlayer.intwidth import I32
from canlayer.params import Param, flag, integer

SECOC_GROUP = "bus security"

SECOC_PARAMS: tuple[Param, ...] = (
    flag("secoc", False, SECOC_GROUP,
         "Authenticated frames (AUTOSAR SecOC style): every message the DBC marks SecOC goes as "
         "a 16-byte CAN FD frame with a 32-bit freshness value and a 32-bit HMAC-SHA256 MAC; a "
         "frame without the key's MAC, or replayed, is refused. The run's other nodes must run "
         "it too (hil run --set secoc=on)."),
    integer("secoc_key_id", "-", 0, 0, 65535, SECOC_GROUP,
            "Key generation: the ECU's SecOC key is derived from the project key and this id "
            "at boot; a new id is a new key (key rotation)."),
)


@dataclass(frozen=True)
class SecOcCal:
    """The part of an ECU's calibration record that ``firmware.node`` reads at boot."""

    enabled: I32  # 0 or 1, as every flag of a record
    key_id: I32


SECOC_OFF = SecOcCal(enabled=0, key_id=0)  # a target that declares no SecOC runs without it


def secoc_cal(values: Mapping[str, object]) -> SecOcCal:
    """The record from resolved calibration values (``SECOC_OFF`` without the parameters)."""
    if "secoc" not in values:
        return SECOC_OFF
    return SecOcCal(enabled=int(values["secoc"]),  # type: ignore[call-overload]
                    key_id=int(values["secoc_key_id"]))  # type: ignore[call-overload]
