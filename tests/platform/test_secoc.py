"""Authenticated frames (``canlayer.secoc``, issue 10 item 6): the MAC, the freshness value, the
secured bus built from the DBCs, and an ECU on it.

The bench-level cases (a third member forging and replaying on a secured lockstep run) are in
``test_hostile.py``; this file checks the blocks they rest on.
"""

from __future__ import annotations

import hashlib
import hmac
import random
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from clihelp import hil
from ecubench import EcuBench, etb_spec

from canlayer.com import ComRx, ComTx, RxMessage, TxMessage
from canlayer.dbc import BusSpec, DbcError
from canlayer.image import DEV_KEY_PATH, load_key
from canlayer.secoc import (
    FV_MAX,
    MAC_BYTE,
    MAC_BYTES,
    SECURED_LENGTH,
    MacKey,
    SecOcLayout,
    SecOcRxState,
    derive_key,
    frame_fv,
    secoc_verify,
    secure,
)
from firmware.common.states import STATE_RUN

KEY = bytes(range(100, 116))
LAYOUT = SecOcLayout(0x0020, 8, MacKey(KEY))
SEC = etb_spec().secured(load_key(DEV_KEY_PATH), 0)


def authentic(rng: random.Random, n: int = 8) -> bytes:
    return rng.randbytes(n)


# ------------------------------------------------------------------------------ the MAC
def test_the_hsm_mac_is_hmac_sha256_truncated() -> None:
    rng = random.Random(1)
    for _ in range(200):
        key, msg = rng.randbytes(16), rng.randbytes(rng.randrange(0, 80))
        assert MacKey(key).mac(msg) == hmac.new(key, msg, hashlib.sha256).digest()[:MAC_BYTES]


def test_the_secured_frame_layout_and_mac_input() -> None:
    """Bytes 0..L-1 the authentic PDU, then 0 padding to 8, the 32-bit FV (little-endian), the
    MAC over data id (big-endian) || the 8 bytes || the FV (big-endian), 4 bytes of it."""
    layout = SecOcLayout(0x1234, 5, MacKey(KEY))
    frame = secure(b"\x01\x02\x03\x04\x05", 0x01020304, layout)
    assert len(frame) == SECURED_LENGTH == 16
    assert frame[:12] == b"\x01\x02\x03\x04\x05\x00\x00\x00\x04\x03\x02\x01"
    assert frame_fv(frame) == 0x01020304
    msg = b"\x12\x34" + bytes(frame[:8]) + b"\x01\x02\x03\x04"
    assert frame[MAC_BYTE:] == hmac.new(KEY, msg, hashlib.sha256).digest()[:MAC_BYTES] == \
        frame[12:16]


def test_keys_differ_per_ecu_key_id_and_project_key() -> None:
    k = load_key(DEV_KEY_PATH)
    keys = {derive_key(k, i, ecu) for i in (0, 1) for ecu in ("etb", "winch", "bench")}
    keys.add(derive_key(bytes(32), 0, "etb"))
    assert len(keys) == 7 and all(len(x) == 16 for x in keys)


# ------------------------------------------------------------------------------ freshness
def test_a_stream_is_accepted_after_any_gap() -> None:
    """The freshness value is sent whole: frames lost in any number (an ECU that did not read
    its inputs while programming, a host stall) leave the receiver in step."""
    rng = random.Random(3)
    st = SecOcRxState()
    fv = 0
    for _ in range(3000):
        fv += 1 + (rng.choice([1, 255, 256, 257, 10_000]) if rng.random() < 0.05 else 0)
        assert secoc_verify(st, secure(authentic(rng), fv, LAYOUT), LAYOUT), fv
        assert st.last_fv == fv
    assert st.n_ok == 3000 and st.n_mac_fail == 0
    assert secoc_verify(st, secure(authentic(rng), FV_MAX, LAYOUT), LAYOUT)
    assert not secoc_verify(st, secure(authentic(rng), FV_MAX, LAYOUT), LAYOUT)


def test_every_replay_every_bit_flip_another_key_and_another_data_id_are_refused() -> None:
    rng = random.Random(4)
    st = SecOcRxState()
    sent = [secure(authentic(rng), fv, LAYOUT) for fv in range(1, 600)]
    for f in sent:
        assert secoc_verify(st, f, LAYOUT)
    before = st.last_fv
    for f in [sent[-1], sent[-2], sent[-256], sent[-257], *rng.sample(sent, 100)]:
        assert not secoc_verify(st, f, LAYOUT)  # a replay, the last frame's included
    # a replay with its freshness value raised: the MAC covers it
    bumped = bytearray(sent[-1])
    bumped[8:12] = (before + 1).to_bytes(4, "little")
    assert not secoc_verify(st, bumped, LAYOUT)
    nxt = secure(authentic(rng), before + 1, LAYOUT)
    for bit in range(8 * SECURED_LENGTH):
        bad = bytearray(nxt)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not secoc_verify(st, bad, LAYOUT), bit
    other_key = SecOcLayout(LAYOUT.data_id, 8, MacKey(bytes(16)))
    other_id = SecOcLayout(0x0021, 8, LAYOUT.key)
    for lay in (other_key, other_id):
        assert not secoc_verify(st, secure(nxt[:8], before + 1, lay), LAYOUT)
    assert not secoc_verify(st, nxt[:15], LAYOUT)  # wrong length
    assert st.last_fv == before and st.n_mac_fail == 4 + 100 + 1 + 8 * 16 + 2 + 1
    assert secoc_verify(st, nxt, LAYOUT)  # the genuine next frame still passes


def test_a_used_up_freshness_counter_stops_the_message() -> None:
    spec = SEC["ETB_ACTUATION"]
    tx = TxMessage(spec.layout, spec.e2e, 1, lambda: [0, 0, 1, 100], True, spec.secoc)
    com = ComTx([tx])
    tx.secoc_tx.fv = FV_MAX - 1
    com.run(0)
    assert len(com.out) == 1 and frame_fv(com.out[0][1]) == FV_MAX
    com.run(1)
    assert com.out == [] and tx.secoc_tx.exhausted and tx.sent == 1


# ------------------------------------------------------------------------------ COM
def _rx(name: str) -> tuple[ComRx, RxMessage]:
    m = SEC[name]
    box = RxMessage(m.layout, m.e2e, 10, None, m.secoc)
    return ComRx([box]), box


def test_com_refuses_a_masquerade_and_the_next_genuine_frame_still_passes() -> None:
    """A frame with a valid CRC, the next counter and the next FV but no key is refused before
    E2E, counted, fills the error bucket and widens the E2E window like a bad CRC, so the
    genuine frame after it (counter + 2) is accepted. A plain 8-byte frame is filtered."""
    m = SEC["ETB_SENSORS"]
    com, box = _rx("ETB_SENSORS")
    vals = [0, 0, 1000, 2000, 5]
    assert com.receive(m.frame_id, bytes(m.encode(vals, 0, 1)), 0) is box
    forged = secure(_e2e_only(m, vals, 1), 2, SecOcLayout(m.secoc.data_id, 8, MacKey(bytes(16))))
    assert com.receive(m.frame_id, bytes(forged), 1) is None
    assert com.rejected_mac() == 1 and box.err_bucket == 3 and box.e2e_state.lost == 1
    assert com.rejected_crc() == 0  # E2E never saw it
    assert com.receive(m.frame_id, bytes(m.encode(vals, 2, 3)), 2) is box
    assert box.values == tuple(m.layout.unpack(m.encode(vals, 2, 3)[:8]))
    assert com.receive(m.frame_id, bytes(_e2e_only(m, vals, 3)), 3) is None
    assert com.filtered_length == 1


def _e2e_only(m, vals: list[int], counter: int) -> bytearray:  # type: ignore[no-untyped-def]
    return etb_spec()[m.name].encode(vals, counter)


# ------------------------------------------------------------------------------ the DBC
def test_the_secured_bus_from_the_dbcs() -> None:
    plain = etb_spec()
    marked = [m.name for m in plain if m.secoc_capable]
    assert marked == [m.name for m in plain if m.e2e is not None]  # every protected message
    for m in SEC:
        if m.secoc_capable:
            assert m.length == 16 and m.secoc is not None
            assert m.secoc.data_id == m.e2e.data_id
            assert m.secoc.auth_length == plain[m.name].length == m.layout.length
        else:
            assert m.secoc is None and m.length == plain[m.name].length
    assert SEC.plain.plain is SEC.plain and SEC.plain.secoc_key_id is None and SEC.secoc_key_id == 0
    assert SEC.secured(load_key(DEV_KEY_PATH), 1).secoc_key_id == 1


def test_bus_dbc_of_a_secured_bus_decodes_its_frames_with_cantools(tmp_path: Path) -> None:
    p = tmp_path / "bus.dbc"
    p.write_text(SEC.merged_dbc_text())
    db = cantools.database.load_file(str(p))
    m = SEC["ETB_SENSORS"]
    data = m.encode([0, 0, 1000, 2000, -7], 9, 0x1234)
    msg = db.get_message_by_frame_id(m.frame_id)
    assert msg.is_fd and msg.length == 16
    d = msg.decode(bytes(data), scaling=False)
    assert (d["Tps1Raw"], d["Tps2Raw"], d["SensorsCounter"], d["SecOcFreshness"]) == (
        1000, 2000, 9, 0x1234)
    assert d["SecOcMac"] == int.from_bytes(data[12:16], "little")
    assert not db.get_message_by_name("ETB_DIAG_REQ").is_fd  # ISO-TP stays classic


def test_dbc_refusals(tmp_path: Path) -> None:
    base = (Path(__file__).resolve().parents[2] / "dbc" / "etb.dbc").read_text()
    bad = base.replace('BA_ "SecOC" BO_ 128 1;', 'BA_ "SecOC" BO_ 128 1;\nBA_ "SecOC" BO_ 2016 1;')
    p = tmp_path / "etb.dbc"
    p.write_text(bad)
    with pytest.raises(DbcError, match="ETB_DIAG_REQ: SecOC needs an E2E-protected message"):
        BusSpec([p])
    p.write_text(base.replace("BO_ 515 ETB_ADAPT: 8 ETB_ECU", "BO_ 515 ETB_ADAPT: 12 ETB_ECU"))
    with pytest.raises(DbcError, match="12-byte frames are not declared"):
        BusSpec([p])


# ------------------------------------------------------------------------------ the ECU
def test_an_ecu_on_the_secured_bus_runs_and_its_frames_verify() -> None:
    bench = EcuBench(secoc=True)
    bench.to_run()
    out = bench.step(30.0)
    assert bench.app.ecu_state == STATE_RUN
    assert all(len(msg.data) == 16 for msg in out)
    act = bench.spec["ETB_ACTUATION"]
    st = SecOcRxState()
    st.last_fv = 30  # the ECU has sent 30 actuation frames before this one
    assert secoc_verify(st, bytes(out[-1].data), act.secoc)


def test_an_ecu_on_the_secured_bus_ignores_plain_frames_and_goes_limp() -> None:
    """The old, unauthenticated frames (valid E2E) reach nothing: filtered by length;
    after the receive timeout the ECU is in LIMP."""
    bench = EcuBench(secoc=True)
    bench.to_run()
    plain = EcuBench()  # builds the plain frames
    for _ in range(20):
        for frame in (plain.bus.frame("ETB_SENSORS", Tps1Raw=1392, Tps2Raw=2703),
                      plain.bus.frame("THROTTLE_DEMAND", DemandPct=30 * 256)):
            bench.node.on_frame(frame)
        bench.node.tick()
    assert bench.app.ecu_state != STATE_RUN
    assert bench.node.rx.filtered_length == 40


def test_hil_run_refuses_secoc_on_classic_can(tmp_path: Path) -> None:
    r = hil("run", "etb", "--duration", "0.1", "--set", "secoc=on", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "error: --set secoc=on needs CAN FD (--can-fd MBIT_S, e.g. --can-fd 2): the secured "
        "frames are 16 bytes"]
    assert not (tmp_path / "o").exists()


def test_hil_busload_with_secoc() -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "busload", "etb", "--can-fd", "5",
                        "--secoc"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    secured = float(r.stdout.split()[1])
    r = subprocess.run([sys.executable, "-m", "hil.cli", "busload", "etb", "--can-fd", "5"],
                       capture_output=True, text=True, timeout=60)
    assert secured > float(r.stdout.split()[1])


def test_a_frame_of_can_fd_length_goes_out_as_fd() -> None:
    msg = EcuBench(secoc=True).bus.frame("ETB_SENSORS", Tps1Raw=1)
    assert isinstance(msg, can.Message) and msg.is_fd and len(msg.data) == 16


@pytest.mark.parametrize("target", ["etb", "winch"])
def test_a_secured_run_has_the_plain_run_s_trace(tmp_path: Path, target: str) -> None:
    """Both targets on the secured bus: the same control, bit for bit, as on the plain CAN FD
    bus (only the frames grow), no frame refused, and frames.log holds 16-byte FD frames."""
    from hilrun import run_scenario

    runs = {}
    for secoc in (False, True):
        out = tmp_path / f"{target}-{int(secoc)}"
        m, _ = run_scenario(out, target=target, duration_s=0.5, seed=2,
                            fd_data_bitrate=2_000_000, sets={"secoc": int(secoc)})
        assert m["secoc"] == secoc and m["frames_rejected"] == 0
        assert m["frames_rejected_by_plant_all"] == 0 and m["final_state"] == "RUN"
        with np.load(out / "trace.npz") as z:
            runs[secoc] = (m, {k: z[k] for k in z.files}, out)
    (_, plain, _), (m, secured, out) = runs[False], runs[True]
    assert plain.keys() == secured.keys() and len(plain["t_ms"]) == 500
    assert all(np.array_equal(plain[k], secured[k]) for k in plain)
    bodies = [line.split()[2] for line in (out / "frames.log").read_text().splitlines()]
    com = [b for b in bodies if b.split("#")[0] not in ("7E0", "7E1", "7E8", "7E9", "7DF")]
    assert com and all(len(b.split("##")[1]) == 1 + 2 * 16 for b in com)
    assert m["bus_load_pct"] > runs[False][0]["bus_load_pct"]
