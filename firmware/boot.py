"""The ECU's non-volatile memory and boot manager: two image banks (A/B) and a boot record, as
files in one directory per ECU (issue 10, item 4). Boot code: it runs before the first tick and
when a download is committed, never in the 1 ms task (no ``# fxp: tick`` marker).

Files in the ECU's directory::

    bank_a.bin, bank_b.bin   the two banks: a calibration image each (``canlayer.image``)
    boot.rec                 the boot record: per bank its state and sequence number
    boots                    how often the ECU booted (every start and every reset)

The rules, which make a half-written image impossible to boot:

* A download goes to the **inactive** bank (the one the ECU did not boot from). It first
  marks that bank erased in the boot record (written atomically: a temporary file, ``fsync``,
  ``rename``, ``fsync`` of the directory), then writes the bank's file.
* The bank becomes bootable only when :meth:`Nvm.commit` has verified it whole (header,
  layout, payload CRC, HMAC tag, the values against the declaration: ``parse_image`` in strict
  mode) and then recorded it valid with a sequence number one above every other.
* :meth:`Nvm.boot` takes the valid bank with the highest sequence number whose file verifies
  again (a bank can rot on disk); if it does not, the other valid one; if neither, the ECU's
  built-in defaults, and it says so (``BootResult.source == "defaults"``, with the reason:
  the ECU reports it as a DTC and a DID).

A crash (the process killed, the power lost) at any moment leaves either the old boot record or
the new one, never a torn one, and a bank that is not recorded valid is never booted.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from canlayer.image import MAX_IMAGE_SIZE, ImageError, parse_image
from canlayer.params import ParamSet

BANKS = ("a", "b")
BOOT_RECORD = "boot.rec"
BOOT_COUNT = "boots"  # the number of boots, a decimal line (UDS DID_BOOT_COUNT)
ERASED, VALID = "erased", "valid"


class NvmError(Exception):
    """A misuse of the memory (one line: the UDS server maps it to a negative response)."""


@dataclass(frozen=True)
class BootResult:
    """What the boot manager chose: ``bank`` ("a", "b", or None for the defaults), its
    ``values`` (the decoded calibration; None for the defaults), its version and sequence
    number, and ``reason`` (why a bank was passed over, or why the defaults run)."""

    source: str  # "bank a", "bank b" or "defaults"
    bank: str | None
    values: Mapping[str, object] | None
    version: tuple[int, int, int] | None
    sequence: int
    reason: str | None


def _write_atomic(path: Path, data: bytes) -> None:
    """``data`` into ``path`` whole or not at all (temporary file, fsync, rename, fsync dir)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Nvm:
    """One ECU's banks and boot record in ``root`` (created if missing)."""

    def __init__(self, root: Path, params: ParamSet, target: str, key: bytes) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.params, self.target, self.key = params, target, key
        self.booted: str | None = None  # the bank the last boot() chose

    # ------------------------------------------------------------------ the record
    def record(self) -> dict[str, dict]:
        """``{bank: {"state": erased|valid, "sequence": n}}``; a missing or unreadable record
        is every bank erased (a fresh ECU)."""
        try:
            rec = json.loads((self.root / BOOT_RECORD).read_text())
            return {b: {"state": rec[b]["state"], "sequence": int(rec[b]["sequence"])}
                    for b in BANKS}
        except (OSError, ValueError, KeyError, TypeError):
            return {b: {"state": ERASED, "sequence": 0} for b in BANKS}

    def _save(self, rec: Mapping[str, Mapping]) -> None:
        _write_atomic(self.root / BOOT_RECORD, (json.dumps(rec, sort_keys=True) + "\n").encode())

    def _bank(self, bank: str) -> Path:
        if bank not in BANKS:
            raise NvmError(f"no bank {bank!r} (banks: {', '.join(BANKS)})")
        return self.root / f"bank_{bank}.bin"

    # ------------------------------------------------------------------ a download
    def inactive(self) -> str:
        """The bank a download goes to: the one not booted (bank a on a fresh ECU that booted
        its defaults, unless a is the valid one)."""
        if self.booted is not None:
            return "b" if self.booted == "a" else "a"
        rec = self.record()
        newest = max(BANKS, key=lambda b: (rec[b]["state"] == VALID, rec[b]["sequence"]))
        return "b" if newest == "a" and rec["a"]["state"] == VALID else "a"

    def erase(self, bank: str) -> None:
        """Mark ``bank`` erased (first, atomically), then empty its file. The bank booted from
        is refused: it must stay bootable until another one is committed."""
        path = self._bank(bank)
        if bank == self.booted:
            raise NvmError(f"bank {bank} is the active bank: a download goes to the other")
        rec = self.record()
        rec[bank] = {"state": ERASED, "sequence": rec[bank]["sequence"]}
        self._save(rec)
        _write_atomic(path, b"")

    def write(self, bank: str, offset: int, data: bytes) -> None:
        """Program ``data`` at ``offset`` of an erased bank (blocks in order: no gap, no
        overwrite, at most ``MAX_IMAGE_SIZE`` bytes)."""
        path = self._bank(bank)
        if self.record()[bank]["state"] != ERASED:
            raise NvmError(f"bank {bank} is not erased")
        size = path.stat().st_size if path.exists() else 0
        if offset != size:
            raise NvmError(f"bank {bank}: a block at {offset}, expected {size}")
        if size + len(data) > MAX_IMAGE_SIZE:
            raise NvmError(f"bank {bank}: more than {MAX_IMAGE_SIZE} bytes")
        with open(path, "ab") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

    def commit(self, bank: str) -> tuple[int, int, int]:
        """Verify the bank whole and record it valid, newest of all; returns its version.
        ``ImageError`` (one line) if it does not verify: the bank stays erased."""
        path = self._bank(bank)
        if self.record()[bank]["state"] != ERASED:
            raise NvmError(f"bank {bank} holds no download to commit")
        image = self._verify(path)
        rec = self.record()
        rec[bank] = {"state": VALID, "sequence": max(r["sequence"] for r in rec.values()) + 1}
        self._save(rec)
        return image.version

    def _verify(self, path: Path):  # type: ignore[no-untyped-def]
        blob = path.read_bytes() if path.exists() else b""
        return parse_image(blob, self.params, self.key, target=self.target, strict=True)

    def bank_bytes(self, bank: str) -> bytes:
        """What ``bank`` holds (empty if it was never written)."""
        path = self._bank(bank)
        return path.read_bytes() if path.exists() else b""

    # ------------------------------------------------------------------ boot
    def count_boot(self) -> int:
        """One more boot of this ECU (the count survives resets and restarts); returns it."""
        path = self.root / BOOT_COUNT
        try:
            n = int(path.read_text())
        except (OSError, ValueError):
            n = 0
        _write_atomic(path, f"{n + 1}\n".encode())
        return n + 1

    def boot(self) -> BootResult:
        """The newest valid bank that verifies, else the other valid one, else the defaults."""
        rec = self.record()
        order = sorted((b for b in BANKS if rec[b]["state"] == VALID),
                       key=lambda b: rec[b]["sequence"], reverse=True)
        passed: list[str] = []
        for bank in order:
            try:
                image = self._verify(self._bank(bank))
            except (ImageError, OSError) as exc:
                passed.append(f"bank {bank}: {exc}")
                continue
            self.booted = bank
            return BootResult(f"bank {bank}", bank, image.values, image.version,
                              rec[bank]["sequence"], "; ".join(passed) or None)
        self.booted = None
        why = "; ".join(passed) or "no valid image in either bank"
        return BootResult("defaults", None, None, None, 0, why)
