"""What the operator map (``GET /ui``) draws: each edge's geometry, and frames of the live state.

``edge_listing`` is the ``edges`` block of ``GET /v1/network?edges=true``: per edge its id, lanes,
speed limit, length, whether a signal controls it, and its polyline in lon/lat (or the net's x/y
metres when the network has no geo-reference). It is columnar, one array per field in edge order
and the polylines' points in one flat array, as the state frames are: a browser parses a few long
arrays several times faster than thousands of small objects. It never changes, so it is built once
per network and kept as JSON text (``with_edges`` splices it into the answer).

``state_frame`` is one event of ``GET /v1/state/events``: the state's age, stale flag and sequence
number, and, when the snapshot is new to the stream, per edge (in ``edge_listing``'s order) the
occupancy and the mean speed over the speed limit as whole percents, and the signal phase. Whole
percents keep a frame of a few thousand edges small enough to send every second.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np

from models.network import RoadNetwork
from service.cancellation import raise_if_cancelling
from service.live_state import LiveState

#: Decimal places of the lon/lat of an edge's shape points: 1e-6 degrees is about 0.1 m.
LONLAT_DECIMALS = 6

_listings: dict[int, tuple[RoadNetwork, bytes]] = {}
_listings_lock = threading.Lock()


def edge_listing(network: RoadNetwork) -> bytes:
    """``"edges": {...}`` (a JSON object member, ``EdgeListingPublic``) for ``network``, cached per network object."""
    with _listings_lock:
        cached = _listings.get(id(network))
        if cached is not None and cached[0] is network:
            return cached[1]
    shapes = network.edge_shapes
    offsets = np.concatenate([[0], np.cumsum([len(s) for s in shapes], dtype=np.int64)])
    points = np.concatenate(shapes) if shapes else np.zeros((0, 2))
    if network.is_georeferenced:
        lon, lat = network.xy_to_lonlat(points[:, 0], points[:, 1])
        coords, crs = np.round(np.column_stack([lon, lat]), LONLAT_DECIMALS), "lonlat"
    else:
        coords, crs = np.round(points, 2), "xy"
    block = {
        "crs": crs,
        "ids": list(network.edge_ids),
        "lanes": network.lanes.astype(int).tolist(),
        "speed_limit": np.round(network.speed_limit, 2).tolist(),
        "length_m": np.round(network.length, 1).tolist(),
        "signalised": network.signalised.astype(bool).tolist(),
        "offsets": offsets.tolist(),
        "coords": coords.ravel().tolist(),
    }
    listing = json.dumps({"edges": block}, separators=(",", ":"), allow_nan=False)[1:-1].encode()
    with _listings_lock:
        if len(_listings) >= 4:  # a process serves one network; tests and benches make a few
            _listings.clear()
        _listings[id(network)] = (network, listing)
    return listing


def with_edges(body: dict[str, Any], network: RoadNetwork) -> bytes:
    """The JSON of ``body`` (a ``NetworkPublic`` without edges) with the network's edge listing added."""
    head = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
    return head[:-1] + b"," + edge_listing(network) + b"}"


def state_frame(live: LiveState, *, with_edges: bool, bridge_status: str | None = None) -> dict[str, Any]:
    """One live-state event (see the module docstring); per-edge arrays only ``with_edges``."""
    view = live.view()
    snapshot = view.snapshot
    frame: dict[str, Any] = {
        "seq": int(snapshot.seq),
        "sim_time": float(snapshot.sim_time),
        "age_s": round(view.age_s, 3),
        "stale": view.stale,
        "live": view.live,
        "stale_after_s": live.stale_after_s,
        "reason": _stale_reason(live, view.live, view.stale, view.age_s, bridge_status),
    }
    if with_edges:
        limit = np.maximum(live.network.speed_limit, 0.1)
        frame["occupancy_pct"] = np.clip(np.rint(snapshot.occupancy * 100), 0, 100).astype(int).tolist()
        frame["speed_pct"] = np.clip(np.rint(snapshot.mean_speed / limit * 100), 0, 200).astype(int).tolist()
        frame["signal"] = snapshot.signal_state.astype(int).tolist()
    return frame


def _stale_reason(live: LiveState, is_live: bool, stale: bool, age_s: float, bridge_status: str | None) -> str | None:
    if not stale:
        return None
    if not is_live:
        return bridge_status or "no live state has arrived (is the bridge running?)"
    return live.unreachable or bridge_status or f"the newest snapshot is {age_s:.1f} s old (limit {live.stale_after_s:g} s)"


def sse_event(name: str, data: dict[str, Any]) -> str:
    """One Server-Sent Event with a JSON ``data`` line."""
    return f"event: {name}\ndata: {json.dumps(data, separators=(',', ':'), allow_nan=False)}\n\n"


async def state_events(live: LiveState, interval_s: float, bridge_status: Callable[[], str | None]) -> AsyncIterator[str]:
    """The ``GET /v1/state/events`` stream: a frame every ``interval_s``, per-edge arrays when the
    snapshot changed since the last frame (and in the first). It ends when the client goes (the
    response's send fails, or Starlette cancels it on the disconnect)."""
    yield "retry: 2000\n\n"
    sent_seq: int | None = None
    while True:
        raise_if_cancelling()
        seq = live.seq
        frame = state_frame(live, with_edges=seq != sent_seq, bridge_status=bridge_status())
        sent_seq = seq
        yield sse_event("state", frame)
        await asyncio.sleep(interval_s)
