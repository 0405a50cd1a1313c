"""Live state of every edge at one simulation time, and its compact wire format.

The wire format is one small JSON header followed by the raw little-endian arrays, so a
2,000-junction map serialises in microseconds and a reader never parses per-edge JSON:

    b"ERSNAP1\\n" | u32 header length | header JSON | array bytes, in header order

The header names each array with its dtype and length; ``from_bytes`` checks all of it.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, TypeVar

import numpy as np

from models.errors import SnapshotFormatError
from models.network import RoadNetwork

MAGIC = b"ERSNAP1\n"

SIGNAL_NONE, SIGNAL_RED, SIGNAL_YELLOW, SIGNAL_GREEN = -1, 0, 1, 2

# Array fields and their wire dtypes; the order is the wire order.
ARRAY_FIELDS: dict[str, str] = {
    "occupancy": "<f4",  # fraction 0-1 of the lane length covered by vehicles (no min gaps), mean over lanes
    "vehicle_count": "<i4",
    "mean_speed": "<f4",  # m/s; the speed limit when the edge is empty
    "travel_time": "<f4",  # s, length / mean speed
    "future_usage": "<i4",  # vehicles whose remaining route includes the edge
    "signal_state": "<i1",  # SIGNAL_* for the edge's controlled link
    "time_to_green": "<f4",  # s until the edge's link turns green; 0 when green or unsignalised
    "time_to_red": "<f4",  # s until the link's current (or next) green ends; 0 when unsignalised
    "green_time": "<f4",  # s, the length of that green; 0 when unsignalised
    "cycle_time": "<f4",  # s until the light's program repeats; 0 when unsignalised or unknown
}
SIGNAL_WINDOW_FIELDS = ("time_to_red", "green_time", "cycle_time")
"""Optional on the wire and in the constructor (zeros: no schedule known), so that a bridge of an
earlier version still feeds the planner, which then charges only ``time_to_green``."""


_T = TypeVar("_T")


@dataclass(eq=False)
class Snapshot:
    """Per-edge arrays of length E (edge order of the RoadNetwork) plus identity and time.

    ``freeze`` makes it immutable, as a published snapshot is: its checks and the arrays derived
    from it are then computed once and kept on it (``derived``), not once per request.
    """

    seq: int
    sim_time: float
    wall_time: float
    fingerprint: str
    occupancy: np.ndarray
    vehicle_count: np.ndarray
    mean_speed: np.ndarray
    travel_time: np.ndarray
    future_usage: np.ndarray
    signal_state: np.ndarray
    time_to_green: np.ndarray
    time_to_red: np.ndarray | None = None
    green_time: np.ndarray | None = None
    cycle_time: np.ndarray | None = None
    _frozen: bool = field(default=False, init=False, repr=False)
    _derived: dict[Hashable, Any] = field(default_factory=dict, init=False, repr=False)

    def __setattr__(self, name: str, value: Any) -> None:
        if getattr(self, "_frozen", False):
            raise AttributeError(f"snapshot {self.seq} is frozen (published); make a changed copy with dataclasses.replace")
        object.__setattr__(self, name, value)

    def freeze(self) -> "Snapshot":
        """Make the fields final and the arrays read-only copies (whoever else holds the arrays
        given may still write theirs); returns self."""
        for name in ARRAY_FIELDS:
            array = getattr(self, name).copy()
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "_frozen", True)
        return self

    @property
    def frozen(self) -> bool:
        return self._frozen

    def derived(self, key: Hashable, compute: Callable[[], _T]) -> _T:
        """``compute()``, kept under ``key`` on a frozen snapshot (the per-snapshot cache; the key
        names what is computed and every parameter it depends on), computed anew otherwise."""
        if not self._frozen:
            return compute()
        try:
            return self._derived[key]
        except KeyError:
            value = compute()
            self._derived[key] = value  # two threads may both compute it: the same value
            return value

    def __post_init__(self) -> None:
        n = None
        for name in SIGNAL_WINDOW_FIELDS:
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(len(self.time_to_green)))
        for name, dtype in ARRAY_FIELDS.items():
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.dtype(dtype).newbyteorder("="))
            if arr.ndim != 1:
                raise ValueError(f"snapshot field {name} must be 1-D, got shape {arr.shape}")
            if n is None:
                n = len(arr)
            elif len(arr) != n:
                raise ValueError(f"snapshot field {name} has {len(arr)} values, expected {n} (one per edge)")
            setattr(self, name, arr)

    @property
    def num_edges(self) -> int:
        return len(self.occupancy)

    def check_values(self, edge_ids: Sequence[str] | None = None) -> None:
        """Raise SnapshotFormatError unless every value is one the planner can use.

        Times, speeds and occupancies are finite and not negative, counts are not negative, and
        ``time_to_green`` is not NaN or negative: it may be +inf, for a link that never turns green
        (``models.paths.signal_wait`` caps it). ``edge_ids`` (the network's) names the first bad edge.
        """
        if not math.isfinite(float(self.sim_time)):
            raise SnapshotFormatError(f"snapshot {self.seq} has sim_time {self.sim_time!r}; the bridge must publish finite simulated seconds")
        for name in ("occupancy", "mean_speed", "travel_time", "vehicle_count", "future_usage", "time_to_green", "time_to_red", "green_time", "cycle_time"):
            values = getattr(self, name)
            usable = ~np.isnan(values) if name in ("time_to_green", "time_to_red") else np.isfinite(values)
            bad = ~usable | (values < 0)
            if bad.any():
                first = int(np.flatnonzero(bad)[0])
                where = f"edge {edge_ids[first]!r}" if edge_ids is not None else f"edge index {first}"
                if name in ("time_to_green", "time_to_red"):
                    kind, allowed = "negative or NaN", "seconds that are not negative (+inf for a light that stays red)"
                else:
                    kind, allowed = "negative or non-finite", "finite values that are not negative"
                raise SnapshotFormatError(
                    f"snapshot {self.seq} has {int(bad.sum())} {kind} {name} values (first on {where}: {values[first]}); "
                    f"the bridge must publish {allowed}"
                )

    def age(self, now: float | None = None) -> float:
        """Seconds since the snapshot was taken, by wall clock."""
        return max(0.0, (time.time() if now is None else now) - self.wall_time)

    @classmethod
    def free_flow(cls, network: RoadNetwork, seq: int = 0, sim_time: float = 0.0) -> "Snapshot":
        """Empty roads at their speed limits: the fallback when no bridge has published yet."""
        e = network.num_edges
        signal = np.where(network.signalised, SIGNAL_GREEN, SIGNAL_NONE).astype(np.int8)
        return cls(
            seq=seq,
            sim_time=sim_time,
            wall_time=time.time(),
            fingerprint=network.fingerprint,
            occupancy=np.zeros(e),
            vehicle_count=np.zeros(e),
            mean_speed=network.speed_limit,
            travel_time=network.free_flow_time,
            future_usage=np.zeros(e),
            signal_state=signal,
            time_to_green=np.zeros(e),
        )

    # ---- wire format -----------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        header = {
            "seq": int(self.seq),
            "sim_time": float(self.sim_time),
            "wall_time": float(self.wall_time),
            "fingerprint": self.fingerprint,
            "num_edges": self.num_edges,
            "arrays": [[name, dtype] for name, dtype in ARRAY_FIELDS.items()],
        }
        head = json.dumps(header, separators=(",", ":")).encode()
        parts = [MAGIC, struct.pack("<I", len(head)), head]
        parts += [getattr(self, name).astype(dtype, copy=False).tobytes() for name, dtype in ARRAY_FIELDS.items()]
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, payload: bytes | memoryview) -> "Snapshot":
        buf = memoryview(payload)
        if bytes(buf[: len(MAGIC)]) != MAGIC:
            raise SnapshotFormatError("not an edgeroute snapshot: bad magic (was it written by another version?)")
        try:
            (head_len,) = struct.unpack_from("<I", buf, len(MAGIC))
            start = len(MAGIC) + 4
            header = json.loads(bytes(buf[start : start + head_len]))
            identity = {
                "seq": int(header["seq"]),
                "sim_time": float(header["sim_time"]),
                "wall_time": float(header["wall_time"]),
                "fingerprint": str(header["fingerprint"]),
            }
            n = int(header["num_edges"])
            if n < 0:
                raise SnapshotFormatError(f"snapshot header has a negative edge count {n}")
            offset = start + head_len
            arrays: dict[str, np.ndarray] = {}
            for name, dtype in header["arrays"]:
                if name not in ARRAY_FIELDS:
                    raise SnapshotFormatError(f"snapshot has unknown array {name!r}")
                if name in arrays:
                    raise SnapshotFormatError(f"snapshot has array {name!r} twice")
                _check_dtype(name, dtype)
                size = np.dtype(dtype).itemsize * n
                if offset + size > len(buf):
                    raise SnapshotFormatError(f"snapshot is truncated in array {name!r}")
                arrays[name] = np.frombuffer(buf, dtype=dtype, count=n, offset=offset)
                offset += size
        except (KeyError, TypeError, ValueError, struct.error) as exc:
            if isinstance(exc, SnapshotFormatError):
                raise
            raise SnapshotFormatError(f"corrupt snapshot header: {exc}") from exc
        missing = set(ARRAY_FIELDS) - set(arrays) - set(SIGNAL_WINDOW_FIELDS)
        if missing:
            raise SnapshotFormatError(f"snapshot lacks arrays {sorted(missing)}")
        if offset != len(buf):
            raise SnapshotFormatError(f"snapshot has {len(buf) - offset} trailing bytes")
        return cls(**identity, **arrays)

    def equals(self, other: "Snapshot") -> bool:
        """Field-by-field equality at wire precision (used by tests and the bus)."""
        if (self.seq, self.sim_time, self.wall_time, self.fingerprint) != (
            other.seq,
            other.sim_time,
            other.wall_time,
            other.fingerprint,
        ):
            return False
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self) if f.name in ARRAY_FIELDS)


def _check_dtype(name: str, dtype: object) -> None:
    # Any other dtype would be cast silently by __post_init__ (an "<f8" occupancy read as float64
    # and narrowed, an "<f4" vehicle_count truncated to int32), or fail later as a bare error.
    expected = ARRAY_FIELDS[name]
    try:
        matches = np.dtype(dtype) == np.dtype(expected)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        matches = False
    if not matches:
        raise SnapshotFormatError(
            f"snapshot array {name!r} has dtype {dtype!r}, but the wire format needs {expected!r}; "
            "publish snapshots with Snapshot.to_bytes from the same edgeroute version as the reader"
        )
