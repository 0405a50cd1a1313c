"""The bridge loop: step SUMO, read a snapshot, publish it, repeat.

``StatePublisher`` is what ``edgeroute bridge`` runs, and what the service runs in a background
thread in embedded mode (with a ``MemoryStateBus`` and a ``stop`` event). Both pace it to the
wall clock with ``realtime_factor``: SUMO itself steps as fast as it can, which would burn a core
and make "live" state run ahead of the clock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from models.errors import EdgerouteError
from simulator_bridge.simulation import Simulation
from simulator_bridge.state_bus import StateBus

log = logging.getLogger("edgeroute.bridge")


@dataclass
class PublisherStats:
    """What a run did, and how long its parts took (wall-clock seconds)."""

    snapshots: int = 0
    simulated_s: float = 0.0
    reloads: int = 0
    step_wall_s: float = 0.0
    read_wall_s: float = 0.0
    publish_wall_s: float = 0.0
    paced_wall_s: float = 0.0
    """Time spent waiting to keep the simulation at ``realtime_factor``; 0 when running flat out."""
    publish_failures: int = 0
    """Snapshots the bus did not take (Redis down or frozen); SUMO stepped on regardless."""
    outages: int = 0
    """Runs of failed publishes that ended with a publish that went through again."""
    read_times_s: list[float] = field(default_factory=list, repr=False)
    publish_times_s: list[float] = field(default_factory=list, repr=False)

    @property
    def mean_read_ms(self) -> float:
        return 1e3 * self.read_wall_s / max(1, self.snapshots)

    @property
    def mean_publish_ms(self) -> float:
        return 1e3 * self.publish_wall_s / max(1, self.snapshots)


def _clock(sim_time: float) -> str:
    seconds = int(round(sim_time))
    return f"{seconds // 3600:02d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class StatePublisher:
    """Publishes a snapshot of ``simulation`` to ``bus`` every ``publish_every`` simulated seconds.

    Numbering resumes after the seq already on the bus, so readers of a bus that outlived an
    earlier bridge keep receiving. ``report`` receives a status line every ``report_every``
    wall-clock seconds (and at the end of a run); None keeps quiet. ``keep_times`` records
    every read and publish duration in the stats, for benchmarks.

    ``realtime_factor`` is the simulated seconds per wall-clock second (1 = real time); 0 runs
    as fast as SUMO can (tests, benchmarks). Each snapshot is published first and the wait comes
    after it, so readers get it fresh; a step slower than its share is not made up by a burst
    later. The wait is on ``stop``, so shutdown does not sit out a pause.
    """

    def __init__(
        self,
        simulation: Simulation,
        bus: StateBus,
        *,
        publish_every: float = 1.0,
        report: Callable[[str], None] | None = None,
        report_every: float = 10.0,
        keep_times: bool = False,
        realtime_factor: float = 0.0,
    ) -> None:
        if not (realtime_factor >= 0 and math.isfinite(realtime_factor)):
            raise ValueError(f"realtime_factor must be 0 (as fast as possible) or a positive number, got {realtime_factor}")
        if not (publish_every > 0 and math.isfinite(publish_every)):
            raise ValueError(f"publish_every must be a positive number of seconds, got {publish_every}")
        steps = publish_every / simulation.step_length
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"publish_every ({publish_every} s) must be a whole number of simulation steps ({simulation.step_length} s)"
            )
        self.simulation = simulation
        self.bus = bus
        self.publish_every = float(publish_every)
        self.report = report
        self.report_every = float(report_every)
        self.keep_times = keep_times
        self.realtime_factor = float(realtime_factor)
        self.stats = PublisherStats()
        self._failing = 0  # snapshots lost in a row to a bus that does not answer
        self._last_vehicles = 0
        self._last_seq = 0

    def run(self, duration: float | None = None, loop: bool = False, stop: threading.Event | None = None) -> PublisherStats:
        """Publish until ``duration`` simulated seconds have passed, the period ends, or ``stop`` is set.

        With ``loop`` the period restarts (``Simulation.reload``) whenever it ends, so only
        ``duration`` or ``stop`` end the run. Starts the simulation if needed; does not close it.
        """
        if duration is not None and not duration >= 0:
            raise ValueError(f"duration must be a non-negative number of simulated seconds, got {duration}")
        sim = self.simulation
        if sim.end_time - sim.begin_time + 1e-9 < self.publish_every:
            raise ValueError(f"the period lasts {sim.end_time - sim.begin_time} s, less than publish_every ({self.publish_every} s)")
        sim.start()
        previous = self.bus.latest()
        if previous is not None and previous.seq >= sim.next_seq:
            sim.next_seq = previous.seq + 1
        stats = self.stats
        simulated_at_start = stats.simulated_s
        next_report = time.monotonic() + self.report_every
        next_publish_at: float | None = None
        while stop is None or not stop.is_set():
            if duration is not None and stats.simulated_s - simulated_at_start + self.publish_every > duration + 1e-9:
                break
            if sim.sim_time + self.publish_every > sim.end_time + 1e-9:
                if not loop:
                    break
                sim.reload()
                stats.reloads += 1
                continue
            self._publish_one()
            if self.realtime_factor > 0:
                next_publish_at = self._pace(next_publish_at, stop)
            if self.report is not None and time.monotonic() >= next_report:
                self.report(self.status_line())
                next_report = time.monotonic() + self.report_every
        if self.report is not None:
            self.report(self.status_line())
        return stats

    def _publish_one(self) -> None:
        stats = self.stats
        started = time.perf_counter()
        self.simulation.step(self.publish_every)
        stepped = time.perf_counter()
        snapshot = self.simulation.read_snapshot()
        read = time.perf_counter()
        try:
            self.bus.publish(snapshot)
        except EdgerouteError as exc:
            # A bus that is down (Redis restarting or frozen) loses this snapshot, not the bridge:
            # SUMO keeps stepping, so the state is current again with the first publish after it returns.
            if self._failing == 0:
                log.warning("the state bus refused a snapshot (%s); stepping on and publishing again when it answers", exc)
            self._failing += 1
            stats.publish_failures += 1
            stats.simulated_s += self.publish_every
            return
        if self._failing:
            log.warning("the state bus answers again: published seq %d after %d lost snapshot(s)", snapshot.seq, self._failing)
            stats.outages += 1
            self._failing = 0
        published = time.perf_counter()
        stats.snapshots += 1
        stats.simulated_s += self.publish_every
        stats.step_wall_s += stepped - started
        stats.read_wall_s += read - stepped
        stats.publish_wall_s += published - read
        if self.keep_times:
            stats.read_times_s.append(read - stepped)
            stats.publish_times_s.append(published - read)
        self._last_vehicles = int(snapshot.vehicle_count.sum())
        self._last_seq = snapshot.seq

    def _pace(self, next_publish_at: float | None, stop: threading.Event | None) -> float:
        """Wait until the next snapshot is due; returns when that is."""
        interval = self.publish_every / self.realtime_factor
        now = time.monotonic()
        # max(..., now): after a slow step the schedule restarts from now instead of catching up.
        due = now + interval if next_publish_at is None else max(next_publish_at + interval, now)
        if due > now:
            if stop is None:
                time.sleep(due - now)
            else:
                stop.wait(due - now)
            self.stats.paced_wall_s += time.monotonic() - now
        return due

    def status_line(self) -> str:
        """One line: simulated clock, seq, vehicles on roads, and mean step/read/publish times."""
        s = self.stats
        if s.snapshots == 0:
            return f"bridge: {self.simulation.period} t={_clock(self.simulation.sim_time)} nothing published yet"
        return (
            f"bridge: {self.simulation.period} t={_clock(self.simulation.sim_time)} seq={self._last_seq} "
            f"vehicles={self._last_vehicles} published={s.snapshots} lost={s.publish_failures} reloads={s.reloads} "
            f"step={1e3 * s.step_wall_s / s.snapshots:.2f}ms read={s.mean_read_ms:.2f}ms publish={s.mean_publish_ms:.2f}ms"
        )
