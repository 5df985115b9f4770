"""canlayer.busload: frame lengths (REFERENCE §7), planned load from the DBC, measured load."""

from __future__ import annotations

import pytest
from ecubench import etb_spec

from canlayer.busload import (
    bus_load_from_dbc,
    bus_load_from_frames,
    bus_load_from_messages,
    frame_bits,
)


def load_dbc():  # type: ignore[no-untyped-def]
    return etb_spec()


def test_reference_frame_lengths() -> None:
    """REFERENCE §7: an 8-byte classic frame is 111 bits nominal, 135 with worst-case stuffing."""
    assert frame_bits(8, worst_case=False) == 111
    assert frame_bits(8, worst_case=True) == 135


@pytest.mark.parametrize("dlc", range(9))
def test_frame_length_formulas(dlc: int) -> None:
    assert frame_bits(dlc, False) == 47 + 8 * dlc
    assert frame_bits(dlc, True) == 55 + 10 * dlc
    assert frame_bits(dlc, False, extended=True) == 67 + 8 * dlc
    assert frame_bits(dlc, True, extended=True) == 80 + 10 * dlc


def test_extended_8_bytes_worst_case_is_160_bits() -> None:
    """Davis et al. 2007: 29-bit id, 8 bytes, worst-case stuffing = 160 bit times."""
    assert frame_bits(8, True, extended=True) == 160


def test_bad_dlc_refused() -> None:
    with pytest.raises(ValueError):
        frame_bits(9, True)


def test_dbc_load_within_budget_at_1_mbit_lockstep() -> None:
    """E2E profile 5 costs one header byte more per frame than profile 2 did (44.8 % before),
    the sync's tick byte (freshness) one more per ms (47.8 % before): 1 ms frames of 5 + 8 + 6 +
    4 bytes (demand, sensors, actuation, sync), 10 ms ones of 5 + 8 + 7 and the 100 ms
    diagnostics and friction estimates of 8 each: 48.92 % worst case, under the 50 % budget
    (the estimates at 10 ms would have taken it to 50.1 %)."""
    load = bus_load_from_dbc(load_dbc(), bitrate=1_000_000, lockstep=True, worst_case=True)
    assert load["total_pct"] <= 49.0
    assert load["total_pct"] == pytest.approx(48.92)
    rows = {r["name"]: r for r in load["rows"]}
    assert "BENCH_SYNC" in rows
    assert all(r["dlc"] <= 8 for r in rows.values())
    assert {n: r["dlc"] for n, r in rows.items()} == {
        "THROTTLE_DEMAND": 5, "ETB_SENSORS": 8, "ETB_ACTUATION": 6, "PLANT_AUX": 5,
        "ETB_STATUS": 8, "ETB_CONTROL": 7, "ETB_DIAG": 8, "ETB_ADAPT": 8, "BENCH_SYNC": 4}
    sensors = rows["ETB_SENSORS"]
    assert (sensors["id"], sensors["dlc"], sensors["cycle_ms"], sensors["bits"]) == (
        0x100,
        8,
        1,
        135,
    )
    assert sensors["load_pct"] == pytest.approx(13.5)
    assert load["total_pct"] == pytest.approx(sum(r["load_pct"] for r in load["rows"]))


def test_bench_sync_counted_only_in_lockstep() -> None:
    db = load_dbc()
    lock = bus_load_from_dbc(db, lockstep=True)
    real = bus_load_from_dbc(db, lockstep=False)
    assert "BENCH_SYNC" not in {r["name"] for r in real["rows"]}
    sync_pct = 100.0 * frame_bits(4, True) * 1000 / 1_000_000  # header and the tick byte
    assert lock["total_pct"] - real["total_pct"] == pytest.approx(sync_pct)


def test_nominal_load_below_worst_case() -> None:
    db = load_dbc()
    assert bus_load_from_dbc(db, worst_case=False)["total_pct"] < bus_load_from_dbc(db)["total_pct"]


def test_windows_on_synthetic_capture() -> None:
    """3 s of 1 kHz 8-byte frames, the middle second with an extra 1 kHz 4-byte frame."""
    ts: list[float] = []
    dlcs: list[int] = []
    for k in range(3000):
        ts.append(10.0 + k * 0.001)
        dlcs.append(8)
        if 1000 <= k < 2000:
            ts.append(10.0 + k * 0.001 + 0.0004)
            dlcs.append(4)
    order = sorted(range(len(ts)), key=ts.__getitem__)
    ts = [ts[i] for i in order]
    dlcs = [dlcs[i] for i in order]
    load = bus_load_from_frames(ts, dlcs, bitrate=1_000_000, window_s=1.0, worst_case=True)
    assert load["n_windows"] == 3
    assert load["windows_pct"] == pytest.approx([13.5, 13.5 + 9.5, 13.5])
    assert load["max_pct"] == pytest.approx(23.0)
    assert load["mean_pct"] == pytest.approx((13.5 * 3 + 9.5) / 3)
    nominal = bus_load_from_frames(ts, dlcs, window_s=1.0, worst_case=False)
    assert nominal["windows_pct"][0] == pytest.approx(11.1)


def test_window_size_and_bitrate_scale() -> None:
    ts = [k * 0.001 for k in range(2000)]
    load = bus_load_from_frames(ts, [8] * 2000, bitrate=500_000, window_s=0.5)
    assert load["n_windows"] == 4
    assert load["windows_pct"] == pytest.approx([27.0] * 4)


def test_short_capture_uses_its_own_duration() -> None:
    ts = [k * 0.001 for k in range(100)]  # 0.1 s
    load = bus_load_from_frames(ts, [8] * 100, window_s=1.0)
    assert load["n_windows"] == 1
    assert load["mean_pct"] == pytest.approx(13.5)


def test_empty_capture() -> None:
    load = bus_load_from_frames([], [])
    assert (load["n_windows"], load["mean_pct"], load["max_pct"]) == (0, 0.0, 0.0)


def test_from_python_can_messages() -> None:
    import can

    msgs = [
        can.Message(timestamp=k * 0.001, arbitration_id=0x100, is_extended_id=False, data=bytes(8))
        for k in range(1000)
    ]
    msgs.append(
        can.Message(timestamp=0.5, arbitration_id=0x18DAF110, is_extended_id=True, data=bytes(8))
    )
    msgs.sort(key=lambda m: m.timestamp)
    load = bus_load_from_messages(msgs)
    assert load["n_windows"] == 1
    assert load["bits_total"] == 1000 * 135 + 160
