"""The ECU's diagnostic side: its boot from NVM, and what its UDS server does to it.

:class:`EcuDiag` belongs to one :class:`~firmware.node.EcuNode`. It owns the ECU's
non-volatile memory (``firmware.boot.Nvm``: two banks and the boot record, or none), boots
from it (the calibration of the newest valid image, else the one the ECU was started with:
its built-in defaults and the command line's values), and implements the
:class:`~firmware.common.uds.DiagPort` the UDS server drives: the programming session's safe
state, the reset, the normal transmit messages, DTC setting, the identifiers, the DTCs, and
the flash driver (erase the inactive bank, write the blocks, check the CRC, commit).

Boot code and the flash driver (file I/O, HMAC, the calibration build) run outside the 1 ms
task: at start, at a reset, and in the programming session, whose control tasks are stopped.

An ECU without a valid image reports it: DID ``DID_BOOT_SOURCE`` says ``defaults`` and why,
and the ``NO_VALID_IMAGE`` DTC (bit ``BOOT_DTC_BIT``, outside the application's DTC memory, so
that it never keeps the control from running) is in every 0x19 answer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from canlayer.dbc import BusSpec
from canlayer.image import MAX_IMAGE_SIZE, ImageError, crc32, read_header, version_text
from canlayer.timebase import TICK_US
from firmware.boot import BootResult, Nvm, NvmError
from firmware.common import uds_defs as d
from firmware.common.isotp import IsoTpServer
from firmware.common.seedkey import secret_words
from firmware.common.uds import (
    NRC_CONDITIONS_NOT_CORRECT,
    NRC_PROGRAMMING_FAILURE,
    DiagPort,
    UdsServer,
)

BOOT_DTC_BIT = 15  # NO_VALID_IMAGE: above every application's DTC bits (a test checks)
BOOT_DTC = ("NO_VALID_IMAGE", "no valid calibration image in either NVM bank: the ECU runs "
            "its built-in defaults", "")
RX_BUFFER_BYTES = d.MAX_BLOCK_LENGTH + 16  # the longest request: a TransferData block
I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1


@dataclass(frozen=True)
class BootInfo:
    """What a boot chose, for the DIDs and the report."""

    source: str  # "bank a", "bank b", "defaults"
    bank: str | None
    version: tuple[int, int, int] | None
    image_crc: int
    reason: str | None
    boots: int

    def as_dict(self) -> dict:
        return {"source": self.source, "bank": self.bank,
                "version": version_text(self.version) if self.version else None,
                "image_crc": f"0x{self.image_crc:08X}", "reason": self.reason,
                "boots": self.boots}


class EcuDiag:
    """One ECU's NVM, boot and UDS server (see the module docstring). ``node`` is the
    :class:`~firmware.node.EcuNode`; ``nvm_dir`` None: no NVM (the flash routines refuse)."""

    def __init__(self, node: Any, spec: BusSpec, nvm_dir: str | Path | None, key: bytes,
                 downgrades: bool = False) -> None:
        self.node = node
        d_ = node.definition
        self.target = d_.target
        self.downgrades = downgrades
        self.nvm = Nvm(Path(nvm_dir), d_.params, d_.target, key) if nvm_dir else None
        self.ids = spec.diag_ids(d_.node)
        self.secret = secret_words(key, d_.target)
        self.live = [(m.name, m.signal_names[i]) for m, i in spec.live_signals(d_.node)]
        self.info = BootInfo("defaults", None, None, 0, "no NVM", 0)
        self.server: UdsServer | None = None
        self._earlier = (0, 0)  # requests and negative answers of the servers before a reset

    # ------------------------------------------------------------------ boot
    def boot(self) -> dict | None:
        """Boot: the calibration values of the image it chose (None: none, the ECU runs the
        calibration it was started with), and a fresh UDS server (a reset forgets every
        session)."""
        values = None
        self._earlier = (self.requests, self.negative)
        if self.nvm is not None:
            boots = self.nvm.count_boot()
            result = self.nvm.boot()
            self.info = self._info(result, boots)
            values = dict(result.values) if result.values is not None else None
        phys, resp, func = self.ids
        isotp = IsoTpServer(phys, resp, func, RX_BUFFER_BYTES)
        seed_state = self.secret[0] ^ self.info.boots ^ 0x2545_F491  # any non-zero start
        self.server = UdsServer(isotp, self._port(), self.secret, seed_state)
        return values

    def _info(self, result: BootResult, boots: int) -> BootInfo:
        crc = 0
        if result.bank is not None and self.nvm is not None:
            crc = read_header(self.nvm.bank_bytes(result.bank)).payload_crc
        return BootInfo(result.source, result.bank, result.version, crc, result.reason, boots)

    @property
    def requests(self) -> int:
        """UDS requests since the start, every reset included."""
        return self._earlier[0] + (self.server.requests if self.server is not None else 0)

    @property
    def negative(self) -> int:
        return self._earlier[1] + (self.server.negative if self.server is not None else 0)

    @property
    def booted_defaults(self) -> bool:
        return self.nvm is not None and self.info.bank is None

    # ------------------------------------------------------------------ the port
    def _port(self) -> DiagPort:
        n = self.node
        return DiagPort(
            programming=n.set_programming, reset=n.request_reset, comm_tx=n.set_comm_tx,
            dtc_setting=n.set_dtc_setting, read_did=self.read_did, dtcs=self.dtcs,
            clear_dtcs=n.clear_dtcs, supported_dtcs=self.supported_dtcs, erase=self._erase,
            write=self._write, download_crc=self._download_crc, commit=self._commit,
            max_download=MAX_IMAGE_SIZE if self.nvm is not None else 0)

    def supported_dtcs(self) -> list[int]:
        return sorted(self.node.definition.dtc_info) + [BOOT_DTC_BIT]

    def dtcs(self) -> list[tuple[int, int, int]]:
        """The latched DTCs: the application's, and NO_VALID_IMAGE after a boot of defaults."""
        out = [(bit, rec.first_tick * TICK_US // 1000, rec.freeze_value)
               for bit, rec in sorted(self.node.app.dtc.records.items())]
        if self.booted_defaults:
            out.append((BOOT_DTC_BIT, 0, 0))
        return out

    def read_did(self, did: int) -> bytes | None:
        info = self.info
        fixed: dict[int, Callable[[], bytes]] = {
            d.DID_SOFTWARE_VERSION: lambda: version_text(info.version or (0, 0, 0)).encode(),
            d.DID_IMAGE_CRC: lambda: info.image_crc.to_bytes(4, "big"),
            d.DID_ACTIVE_BANK: lambda: bytes((d.BANK_CODES[info.bank],)),
            d.DID_BOOT_COUNT: lambda: info.boots.to_bytes(4, "big"),
            d.DID_BOOT_SOURCE: lambda: (info.source + (f": {info.reason}" if info.reason
                                                       else "")).encode("ascii", "replace")[:200],
            d.DID_ECU_STATE: lambda: bytes((self.node.app.ecu_state,)),
        }
        if did in fixed:
            return fixed[did]()
        i = did - d.DID_LIVE_BASE
        if 0 <= i < len(self.live):
            fw = self.node.definition.signal_map[self.live[i]]
            value = int(getattr(self.node.app, fw.var))
            return max(I32_MIN, min(I32_MAX, value)).to_bytes(4, "big", signed=True)
        return None

    # ------------------------------------------------------------------ the flash driver
    def _nvm(self) -> Nvm:
        if self.nvm is None:
            raise ValueError("this ECU has no NVM")
        return self.nvm

    def _erase(self) -> None:
        nvm = self._nvm()
        try:
            nvm.erase(nvm.inactive())
        except (NvmError, OSError) as exc:
            raise ValueError(str(exc)) from None

    def _write(self, offset: int, data: bytes) -> None:
        nvm = self._nvm()
        try:
            nvm.write(nvm.inactive(), offset, data)
        except (NvmError, OSError) as exc:
            raise ValueError(str(exc)) from None

    def _download_crc(self) -> int:
        nvm = self._nvm()
        return crc32(nvm.bank_bytes(nvm.inactive()))

    def _commit(self) -> tuple[int, str] | None:
        """Verify the downloaded image and make its bank the newest valid one; or why not."""
        if self.nvm is None:
            return NRC_CONDITIONS_NOT_CORRECT, "this ECU has no NVM"
        nvm = self.nvm
        bank = nvm.inactive()
        try:
            header = read_header(nvm.bank_bytes(bank))
        except ImageError as exc:
            return NRC_PROGRAMMING_FAILURE, str(exc)
        if header.target != self.target:
            return (NRC_CONDITIONS_NOT_CORRECT,
                    f"image for {header.target}, this ECU is {self.target}")
        active = self.info.version
        if not self.downgrades and active is not None and header.version < active:
            return (NRC_CONDITIONS_NOT_CORRECT,
                    f"version {header.version_text} is older than the active "
                    f"{version_text(active)} and downgrades are off")
        try:
            nvm.commit(bank)
        except (ImageError, NvmError) as exc:
            return NRC_PROGRAMMING_FAILURE, str(exc)
        return None
