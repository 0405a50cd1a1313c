"""Snapshot wire format: exact round trip, and a clear SnapshotFormatError for every kind of bad bytes."""

from __future__ import annotations

import dataclasses
import json
import struct

import numpy as np
import pytest

from models.errors import SnapshotFormatError
from models.network import RoadNetwork
from models.snapshot import ARRAY_FIELDS, MAGIC, SIGNAL_GREEN, SIGNAL_NONE, SIGNAL_RED, SIGNAL_WINDOW_FIELDS, Snapshot


def make_snapshot(num_edges: int = 5, seq: int = 7) -> Snapshot:
    rng = np.random.default_rng(seq)
    return Snapshot(
        seq=seq,
        sim_time=28800.0 + seq,
        wall_time=1.7e9 + 0.125,
        fingerprint="ab" * 32,
        occupancy=rng.random(num_edges),
        vehicle_count=rng.integers(0, 40, num_edges),
        mean_speed=rng.random(num_edges) * 14,
        travel_time=rng.random(num_edges) * 100,
        future_usage=rng.integers(0, 90, num_edges),
        signal_state=rng.choice([SIGNAL_NONE, SIGNAL_RED, SIGNAL_GREEN], num_edges),
        time_to_green=np.where(rng.random(num_edges) < 0.5, 0.0, np.inf),
        time_to_red=rng.random(num_edges) * 60,
        green_time=rng.random(num_edges) * 30,
        cycle_time=np.full(num_edges, 90.0),
    )


def split(payload: bytes) -> tuple[dict, bytes]:
    """Header dict and array bytes of a payload (to build corrupt variants)."""
    (head_len,) = struct.unpack_from("<I", payload, len(MAGIC))
    start = len(MAGIC) + 4
    return json.loads(payload[start : start + head_len]), payload[start + head_len :]


def join(header: dict, body: bytes) -> bytes:
    head = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + body


def test_round_trip_is_exact_at_wire_precision() -> None:
    original = make_snapshot()
    decoded = Snapshot.from_bytes(original.to_bytes())
    assert decoded.equals(original)
    assert (decoded.seq, decoded.sim_time, decoded.wall_time) == (7, 28807.0, 1.7e9 + 0.125)
    for name, dtype in ARRAY_FIELDS.items():
        assert getattr(decoded, name).dtype == np.dtype(dtype).newbyteorder("=")
    # float64 inputs are stored as float32, so the round trip equals the float32 values.
    np.testing.assert_array_equal(decoded.occupancy, original.occupancy.astype(np.float32))
    assert np.isinf(decoded.time_to_green).any()


def test_wire_size_is_header_plus_raw_arrays() -> None:
    snapshot = make_snapshot(num_edges=5700)
    payload = snapshot.to_bytes()
    per_edge = sum(np.dtype(d).itemsize for d in ARRAY_FIELDS.values())  # 4+4+4+4+4+1+4 + 3 * 4 = 37 bytes
    assert per_edge == 37
    header, body = split(payload)
    assert len(body) == 5700 * 37
    assert header["num_edges"] == 5700


def test_a_payload_without_green_windows_reads_as_no_schedule() -> None:
    """An earlier bridge sends no green-window arrays: they read as zeros (no schedule known)."""
    original = make_snapshot()
    header, body = split(original.to_bytes())
    kept = [[name, dtype] for name, dtype in header["arrays"] if name not in SIGNAL_WINDOW_FIELDS]
    header["arrays"] = kept
    body = body[: sum(np.dtype(d).itemsize for _, d in kept) * original.num_edges]
    decoded = Snapshot.from_bytes(join(header, body))
    for name in SIGNAL_WINDOW_FIELDS:
        np.testing.assert_array_equal(getattr(decoded, name), np.zeros(original.num_edges), err_msg=name)
    np.testing.assert_array_equal(decoded.time_to_green, original.time_to_green.astype(np.float32))


def test_empty_network_round_trips() -> None:
    decoded = Snapshot.from_bytes(make_snapshot(num_edges=0).to_bytes())
    assert decoded.num_edges == 0


def test_memoryview_input_is_accepted() -> None:
    original = make_snapshot()
    assert Snapshot.from_bytes(memoryview(original.to_bytes())).equals(original)


def test_free_flow_uses_speed_limits(default_scenario_dir) -> None:
    network = RoadNetwork.from_net_xml(next(default_scenario_dir.glob("*.net.xml")))
    snapshot = Snapshot.free_flow(network)
    np.testing.assert_array_equal(snapshot.mean_speed, network.speed_limit.astype(np.float32))
    np.testing.assert_array_equal(snapshot.signal_state == SIGNAL_GREEN, network.signalised)
    assert snapshot.vehicle_count.sum() == 0 and snapshot.num_edges == network.num_edges
    assert Snapshot.from_bytes(snapshot.to_bytes()).equals(snapshot)


def test_arrays_of_different_lengths_are_refused() -> None:
    fields = {name: np.zeros(3) for name in ARRAY_FIELDS}
    fields["future_usage"] = np.zeros(4)
    with pytest.raises(ValueError, match="future_usage has 4 values, expected 3"):
        Snapshot(seq=1, sim_time=0.0, wall_time=0.0, fingerprint="", **fields)


def corrupt_variants() -> dict[str, tuple[bytes, str]]:
    payload = make_snapshot().to_bytes()
    header, body = split(payload)
    variants: dict[str, tuple[bytes, str]] = {
        "bad magic": (b"XXSNAP1\n" + payload[len(MAGIC) :], "bad magic"),
        "empty": (b"", "bad magic"),
        "cut in header length": (payload[: len(MAGIC) + 2], "corrupt snapshot header"),
        "cut in header": (payload[: len(MAGIC) + 10], "corrupt snapshot header"),
        "cut in arrays": (payload[:-3], "truncated"),
        "trailing bytes": (payload + b"\0", "trailing bytes"),
        "header not json": (MAGIC + struct.pack("<I", 3) + b"{{{" + body, "corrupt snapshot header"),
    }
    unknown = dict(header, arrays=header["arrays"] + [["colour", "<f4"]])
    variants["unknown array"] = (join(unknown, body), "unknown array 'colour'")
    missing = dict(header, arrays=header["arrays"][1:])  # occupancy, which every snapshot needs
    variants["missing array"] = (join(missing, body[4 * header["num_edges"] :]), "lacks arrays")
    twice = dict(header, arrays=header["arrays"][:-1] + [header["arrays"][0]])
    variants["array twice"] = (join(twice, body), "twice")
    negative = dict(header, num_edges=-1)
    variants["negative edge count"] = (join(negative, body), "negative edge count")
    no_seq = {k: v for k, v in header.items() if k != "seq"}
    variants["header lacks seq"] = (join(no_seq, body), "corrupt snapshot header")
    bad_dtype = dict(header, arrays=[[header["arrays"][0][0], "not-a-dtype"]] + header["arrays"][1:])
    variants["bad dtype"] = (join(bad_dtype, body), r"array 'occupancy' has dtype 'not-a-dtype', but the wire format needs '<f4'")
    # Same byte count, so it used to be read as float32 bits reinterpreted and cast to int32.
    as_float = dict(header, arrays=[a if a[0] != "vehicle_count" else ["vehicle_count", "<f4"] for a in header["arrays"]])
    variants["float vehicle count"] = (join(as_float, body), r"array 'vehicle_count' has dtype '<f4', but the wire format needs '<i4'")
    # Twice the bytes: "<f8" occupancy with a body sized to match, which used to be accepted and narrowed.
    n = header["num_edges"]
    wide = dict(header, arrays=[a if a[0] != "occupancy" else ["occupancy", "<f8"] for a in header["arrays"]])
    variants["double occupancy"] = (join(wide, np.zeros(n).tobytes() + body[4 * n :]), r"'occupancy' has dtype '<f8'.*needs '<f4'")
    not_a_string = dict(header, arrays=[a if a[0] != "signal_state" else ["signal_state", 1] for a in header["arrays"]])
    variants["dtype not a string"] = (join(not_a_string, body), r"'signal_state' has dtype 1, but the wire format needs '<i1'")
    return variants


@pytest.mark.parametrize("case", list(corrupt_variants()))
def test_corrupt_bytes_raise_snapshot_format_error(case: str) -> None:
    payload, message = corrupt_variants()[case]
    with pytest.raises(SnapshotFormatError, match=message):
        Snapshot.from_bytes(payload)


def test_a_frozen_snapshot_is_final_and_keeps_what_is_derived_from_it() -> None:
    occupancy = np.full(5, 0.25)
    snap = make_snapshot()
    snap.occupancy = occupancy
    calls: list[int] = []

    def compute() -> float:
        calls.append(1)
        return float(snap.occupancy.sum())

    # Not frozen: computed on every call, since the arrays may still change.
    assert snap.derived("total", compute) == snap.derived("total", compute) == 1.25 and len(calls) == 2
    assert snap.freeze() is snap and snap.frozen
    occupancy[:] = 1.0  # the caller's array: the frozen snapshot holds its own copy
    assert snap.derived("total", compute) == snap.derived("total", compute) == 1.25 and len(calls) == 3
    with pytest.raises(ValueError, match="read-only"):
        snap.occupancy[0] = 0.5
    with pytest.raises(AttributeError, match="frozen"):
        snap.seq = 8
    # A changed copy is a new, unfrozen snapshot with nothing derived yet.
    copy = dataclasses.replace(snap, seq=8)
    assert not copy.frozen and copy.derived("total", compute) == 1.25 and len(calls) == 4
