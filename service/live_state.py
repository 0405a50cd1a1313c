"""The live road state a worker plans on: the newest snapshot, held in memory.

``LiveState`` is read on every request without any I/O. A ``BusFollower`` thread feeds it from a
state bus (a ``MemoryStateBus`` fed by ``service.bridge_process.SupervisedBridge`` in embedded mode,
a ``RedisStateBus`` on an edge node); while Redis does not answer, the state is marked unreachable
(routes say ``stale``) and the last snapshot stays in use. Each snapshot passes through a
``TravelTimeSmoother`` first, so ``latest`` and ``snapshot()`` are smoothed, as the models were
trained. With no snapshot yet, ``snapshot()`` is the network at free flow and the state is stale.
Design notes: docs/architecture.md#service-live-state
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from models.errors import EdgerouteError, SnapshotFormatError
from models.network import RoadNetwork
from models.paths import check_snapshot
from models.snapshot import Snapshot
from models.travel_time import TravelTimeSmoother
from service.traffic_history import TrafficHistory

log = logging.getLogger("edgeroute.service.state")


@dataclass(frozen=True)
class StateView:
    """What a request plans on: the snapshot, its age and whether it may be trusted as live."""

    snapshot: Snapshot
    age_s: float
    stale: bool
    live: bool
    """False when ``snapshot`` is the free-flow fallback (nothing was ever received)."""


class LiveState:
    """The newest snapshot of this node's network, with its staleness (see the module docstring)."""

    def __init__(self, network: RoadNetwork, *, stale_after_s: float, clock: Callable[[], float] = time.time,
                 history: TrafficHistory | None = None) -> None:
        if not stale_after_s > 0:
            raise ValueError(f"stale_after_s must be positive, got {stale_after_s}")
        self.network = network
        self.history = history
        """Every accepted snapshot is offered to it: the traffic record that uploads are profiled against."""
        self.stale_after_s = float(stale_after_s)
        self._clock = clock
        self._latest: Snapshot | None = None
        self._free_flow = Snapshot.free_flow(network).freeze()
        check_snapshot(network, self._free_flow)
        self._travel_times = TravelTimeSmoother(network)
        self._unreachable: str | None = None
        self._rejected = 0
        self._logged_rejections: set[str] = set()
        self._lock = threading.Lock()

    def publish(self, snapshot: Snapshot) -> bool:
        """Make ``snapshot`` the latest; False (and logged) when it is for another network or broken.

        A broken snapshot (NaN or infinite speeds, which the smoother refuses before changing its
        average) is skipped like a foreign one: the last good snapshot stays in use and the feed
        carries on, rather than the bridge thread stopping on one bad step.
        """
        if snapshot.fingerprint != self.network.fingerprint or snapshot.num_edges != self.network.num_edges:
            self._reject(
                "foreign",
                "ignoring live state for network %s… (%d edges): this node serves %s… (%d edges); "
                "run the bridge on the same scenario as the service",
                snapshot.fingerprint[:12], snapshot.num_edges, self.network.fingerprint[:12], self.network.num_edges,
            )  # fmt: skip
            return False
        try:
            smoothed = self._travel_times.update(snapshot)  # frozen: checked here, once, for every request
            check_snapshot(self.network, smoothed)
        except SnapshotFormatError as exc:
            self._reject("broken", "ignoring a broken live-state snapshot, serving the last good one: %s", exc)
            return False
        with self._lock:
            self._latest = smoothed
            self._unreachable = None
        if self.history is not None:
            self.history.observe(smoothed)
        return True

    def _reject(self, reason: str, message: str, *args: object) -> None:
        # Logged once per reason: a misconfigured bridge repeats the same fault on every step, and
        # one broken snapshot must not silence the error that the bridge runs another scenario.
        with self._lock:
            self._rejected += 1
            first = reason not in self._logged_rejections
            self._logged_rejections.add(reason)
        if first:
            log.error(message, *args)

    def mark_unreachable(self, reason: str) -> None:
        """The state source stopped answering: keep the last snapshot but report it stale."""
        with self._lock:
            was = self._unreachable
            self._unreachable = reason
        if was is None:
            log.warning("live state unreachable, serving the last snapshot as stale: %s", reason)

    def mark_reachable(self) -> None:
        with self._lock:
            was = self._unreachable
            self._unreachable = None
        if was is not None:
            log.info("live state reachable again")

    @property
    def latest(self) -> Snapshot | None:
        return self._latest

    @property
    def unreachable(self) -> str | None:
        return self._unreachable

    @property
    def rejected(self) -> int:
        """Snapshots refused: taken on another network, or broken (see ``publish``)."""
        return self._rejected

    @property
    def seq(self) -> int:
        latest = self._latest
        return 0 if latest is None else int(latest.seq)

    def age(self) -> float | None:
        """Wall seconds since the latest snapshot was taken; None when there is none."""
        latest = self._latest
        return None if latest is None else latest.age(self._clock())

    @property
    def stale(self) -> bool:
        age = self.age()
        return age is None or age > self.stale_after_s or self._unreachable is not None

    def snapshot(self) -> Snapshot:
        """The latest snapshot, or free-flow roads when none has arrived."""
        latest = self._latest
        return self._free_flow if latest is None else latest

    def view(self) -> StateView:
        latest = self._latest
        if latest is None:
            return StateView(self._free_flow, 0.0, True, False)
        age = latest.age(self._clock())
        stale = age > self.stale_after_s or self._unreachable is not None
        return StateView(latest, age, stale, True)


# ---- feeding threads --------------------------------------------------------------------------


class BusFollower:
    """A daemon thread that copies every snapshot of a bus subscription into a ``LiveState``.

    ``subscribe`` opens a new subscription; it is called again after a failure, with a growing
    pause (up to ``max_backoff_s``), so a Redis restart is survived without a worker restart.
    """

    def __init__(
        self,
        live: LiveState,
        subscribe: Callable[[], object],
        *,
        name: str = "state-follower",
        poll_s: float = 0.5,
        max_backoff_s: float = 2.0,
    ) -> None:
        self.live = live
        self._subscribe = subscribe
        self._poll_s = poll_s
        self._max_backoff_s = max_backoff_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.received = 0

    def start(self) -> "BusFollower":
        self._thread.start()
        return self

    def _run(self) -> None:
        backoff = 0.05
        while not self._stop.is_set():
            subscription = None
            try:
                subscription = self._subscribe()
                self.live.mark_reachable()
                backoff = 0.05
                while not self._stop.is_set():
                    snapshot = subscription.next(self._poll_s)  # type: ignore[attr-defined]
                    if snapshot is not None:
                        self.received += 1
                        self.live.publish(snapshot)
            except EdgerouteError as exc:
                self.live.mark_unreachable(str(exc))
            except Exception:  # a bug in a feed must not kill the worker's only state source silently
                log.exception("live-state follower failed; retrying")
                self.live.mark_unreachable("the live-state follower failed (see the log)")
            finally:
                if subscription is not None:
                    try:
                        subscription.close()  # type: ignore[attr-defined]
                    except Exception:
                        log.debug("closing a failed subscription raised", exc_info=True)
            self._stop.wait(backoff)
            backoff = min(self._max_backoff_s, backoff * 2)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

