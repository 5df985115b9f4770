"""The boot manager's banks and boot record (``firmware.boot``): a download goes to the inactive
bank and becomes bootable only once verified; an interruption at any step boots the previous
image; a rotten or forged bank is passed over; no valid image boots the defaults and says why.
(The interruption is a fresh ``Nvm`` on the same files after each step: what a killed ECU
process finds when it restarts. The UDS download that drives these steps comes later.)"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from canlayer.image import ImageError, build_image
from firmware.boot import BootResult, Nvm, NvmError
from firmware.etb.calibration import PARAMS as ETB_PARAMS
from firmware.winch.calibration import PARAMS as WINCH_PARAMS

KEY = bytes(range(32))
BLOCK = 64  # bytes a TransferData block carries here


def nvm(root: Path) -> Nvm:
    return Nvm(root, ETB_PARAMS, "etb", KEY)


def image(kp_bandwidth_hz: float, version: tuple[int, int, int], key: bytes = KEY) -> bytes:
    return build_image(ETB_PARAMS, "etb", {"pos_bandwidth_hz": kp_bandwidth_hz}, version, key)


def flash(n: Nvm, blob: bytes, stop_after: int | None = None) -> str:
    """Erase, write in blocks, commit; stop after ``stop_after`` steps (a crash)."""
    bank = n.inactive()
    steps = [lambda: n.erase(bank)]
    for off in range(0, len(blob), BLOCK):
        steps.append(lambda off=off: n.write(bank, off, blob[off:off + BLOCK]))
    steps.append(lambda: n.commit(bank))
    for i, step in enumerate(steps):
        if stop_after is not None and i == stop_after:
            return bank
        step()
    return bank


def test_a_fresh_ecu_boots_its_defaults_and_says_why(tmp_path: Path) -> None:
    r = nvm(tmp_path).boot()
    assert r == BootResult("defaults", None, None, None, 0, "no valid image in either bank")


def test_a_flashed_image_boots_and_the_next_goes_to_the_other_bank(tmp_path: Path) -> None:
    n = nvm(tmp_path)
    n.boot()
    assert flash(n, image(12.0, (1, 0, 0))) == "a"
    r = nvm(tmp_path).boot()
    assert (r.source, r.version, r.values["pos_bandwidth_hz"]) == ("bank a", (1, 0, 0), 12.0)
    n = nvm(tmp_path)
    n.boot()
    assert n.inactive() == "b"
    with pytest.raises(NvmError, match="active bank"):
        n.erase("a")
    flash(n, image(14.0, (1, 1, 0)))
    r = nvm(tmp_path).boot()
    assert (r.source, r.version, r.sequence) == ("bank b", (1, 1, 0), 2)


def test_an_interruption_at_every_step_boots_the_previous_image(tmp_path: Path) -> None:
    """Killed after each step of the second flash (the erase, every block, before the commit):
    the restarted ECU boots the first image, and a fresh flash then takes."""
    old, new = image(12.0, (1, 0, 0)), image(14.0, (2, 0, 0))
    steps = 2 + -(-len(new) // BLOCK)  # erase, the blocks, commit
    for stop in range(steps):
        root = tmp_path / f"stop{stop}"
        n = nvm(root)
        n.boot()
        flash(n, old)
        n = nvm(root)
        n.boot()
        flash(n, new, stop_after=stop)
        r = nvm(root).boot()  # restart
        assert (r.source, r.version) == ("bank a", (1, 0, 0)), stop
        n = nvm(root)
        n.boot()
        flash(n, new)
        assert nvm(root).boot().version == (2, 0, 0), stop


def test_a_bank_that_does_not_verify_is_never_made_bootable(tmp_path: Path) -> None:
    n = nvm(tmp_path)
    n.boot()
    bad = bytearray(image(12.0, (1, 0, 0)))
    bad[40] ^= 1  # a payload bit
    bank = n.inactive()
    n.erase(bank)
    n.write(bank, 0, bytes(bad))
    with pytest.raises(ImageError, match="CRC"):
        n.commit(bank)
    forged = image(12.0, (1, 0, 0), key=bytes(32))
    n.erase(bank)
    n.write(bank, 0, forged)
    with pytest.raises(ImageError, match="tag"):
        n.commit(bank)
    winch = build_image(WINCH_PARAMS, "winch", {}, (1, 0, 0), KEY)
    n.erase(bank)
    n.write(bank, 0, winch)
    with pytest.raises(ImageError, match="target"):
        n.commit(bank)
    assert nvm(tmp_path).boot().source == "defaults"


def test_a_rotten_bank_falls_back_to_the_other(tmp_path: Path) -> None:
    n = nvm(tmp_path)
    n.boot()
    flash(n, image(12.0, (1, 0, 0)))
    n = nvm(tmp_path)
    n.boot()
    flash(n, image(14.0, (2, 0, 0)))
    path = tmp_path / "bank_b.bin"
    blob = bytearray(path.read_bytes())
    blob[50] ^= 0x80
    path.write_bytes(bytes(blob))
    r = nvm(tmp_path).boot()
    assert (r.source, r.version) == ("bank a", (1, 0, 0))
    assert "bank b" in r.reason and "CRC" in r.reason
    (tmp_path / "bank_a.bin").write_bytes(b"")
    r = nvm(tmp_path).boot()
    assert r.source == "defaults" and "bank a" in r.reason and "bank b" in r.reason


def test_blocks_in_order_only_and_a_torn_record_is_no_valid_bank(tmp_path: Path) -> None:
    n = nvm(tmp_path)
    n.boot()
    n.erase("a")
    n.write("a", 0, b"x" * 10)
    with pytest.raises(NvmError, match="expected 10"):
        n.write("a", 20, b"y")
    with pytest.raises(NvmError, match="no bank"):
        n.write("c", 0, b"")
    (tmp_path / "boot.rec").write_text('{"a": {"state": "val')  # torn by hand
    assert nvm(tmp_path).record()["a"]["state"] == "erased"
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]  # no temporary file left
