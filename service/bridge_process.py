"""The embedded SUMO bridge as a supervised child process.

libsumo runs SUMO inside the calling process and holds the GIL while it steps, so a bridge thread
of the service could freeze every request with it, and a segfault in SUMO would kill the service
and every in-memory profile, trip and uploaded model. ``SupervisedBridge`` runs the bridge
(``Simulation`` + ``StatePublisher``) in a child process instead: the child sends each snapshot
(``Snapshot.to_bytes``) through a pipe, and a supervisor thread here publishes it to the service's
in-memory bus. Each snapshot is the child's heartbeat. When the child exits (an error, a crash, a
kill) or sends nothing for ``hang_after_s`` (``startup_grace_s`` for its first snapshot), the
supervisor kills it and starts a new one after a back-off that doubles up to ``max_backoff_s``
(reset once a child publishes again). Meanwhile the service answers on the last state, marked
stale once it is older than ``stale_after_s``, and ``status`` says why for ``/readyz``. A new
child continues the sequence numbers, so readers take its snapshots as newer.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from models.snapshot import Snapshot

log = logging.getLogger("edgeroute.service.bridge")


class _PipeBus:
    """The child's side of the bus: each published snapshot goes down the pipe as bytes."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection

    def publish(self, snapshot: Snapshot) -> None:
        self.connection.send_bytes(snapshot.to_bytes())

    def latest(self) -> Snapshot | None:
        return None  # the supervisor passes the sequence number to continue from (``first_seq``)


def run_bridge_child(scenario_dir: str, period: str, speed: float, seed: int, first_seq: int, connection: Connection) -> None:
    """The child process: SUMO for ``period``, looping, one snapshot a simulated second down the pipe."""
    # Imported here: libsumo loads in the child only.
    from simulator_bridge.publisher import StatePublisher
    from simulator_bridge.scenario import Scenario
    from simulator_bridge.simulation import Simulation

    scenario = Scenario.load(Path(scenario_dir))
    simulation = Simulation(scenario, period, seed=seed)
    simulation.next_seq = first_seq
    publisher = StatePublisher(simulation, _PipeBus(connection), publish_every=1.0, realtime_factor=speed)  # type: ignore[arg-type]
    try:
        with simulation:
            publisher.run(loop=True)
    except (BrokenPipeError, EOFError, OSError):
        pass  # the service went away: nothing to publish to


class SupervisedBridge:
    """SUMO in a child process that is restarted after a crash, an error or a hang (module docstring)."""

    def __init__(
        self,
        scenario_dir: Path,
        period: str,
        bus: Any,
        *,
        speed: float = 1.0,
        seed: int = 0,
        hang_after_s: float = 10.0,
        startup_grace_s: float = 120.0,
        max_backoff_s: float = 30.0,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        if not (hang_after_s > 0 and startup_grace_s > 0 and max_backoff_s > 0):
            raise ValueError("hang_after_s, startup_grace_s and max_backoff_s must be positive")
        self.scenario_dir, self.period, self.bus = Path(scenario_dir), period, bus
        self.speed, self.seed = float(speed), int(seed)
        self.hang_after_s, self.startup_grace_s, self.max_backoff_s = hang_after_s, startup_grace_s, max_backoff_s
        self.published = 0
        self.restarts = 0
        self.last_seq = 0
        self.last_failure: str | None = None
        self.publishing = False
        """True from a child's first snapshot until it stops sending."""
        self.child: multiprocessing.process.BaseProcess | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._supervise, name="bridge-supervisor", daemon=True)
        self._context = multiprocessing.get_context("spawn")  # no fork of a process with threads and an event loop

    def start(self) -> "SupervisedBridge":
        self._thread.start()
        return self

    @property
    def hang_limit_s(self) -> float:
        """Silence after which a running child counts as hung: ``hang_after_s``, or three snapshot
        intervals when the bridge is paced slower than one snapshot in ``hang_after_s / 3``."""
        return max(self.hang_after_s, 3.0 / self.speed)

    @property
    def status(self) -> str | None:
        """Why the bridge is not publishing right now (None when it is)."""
        if self.publishing:
            return None
        if self.last_failure is None:
            return "the bridge is starting SUMO"
        return f"the bridge is restarting after {self.last_failure} (restart {self.restarts})"

    def _supervise(self) -> None:
        backoff = 1.0
        while not self._stop.is_set():
            published_before = self.published
            try:
                failure = self._run_child()
            except Exception as exc:  # a child that cannot start, a snapshot that does not decode
                log.exception("embedded bridge supervisor")
                failure = f"{type(exc).__name__}: {exc}"
            if self._stop.is_set():
                return
            self.publishing = False
            self.last_failure = failure
            backoff = 1.0 if self.published > published_before + 10 else min(self.max_backoff_s, backoff * 2)
            self.restarts += 1
            log.error("embedded bridge: %s; restarting it in %.0f s (restart %d); serving on the last state meanwhile", failure, backoff, self.restarts)
            self._stop.wait(backoff)

    def _run_child(self) -> str:
        """Run one child until it fails; what happened to it."""
        receiver, sender = self._context.Pipe(duplex=False)
        self.publishing = False
        child = self._context.Process(
            target=run_bridge_child,
            args=(str(self.scenario_dir), self.period, self.speed, self.seed, self.last_seq + 1, sender),
            name="edgeroute-bridge",
            daemon=True,
        )
        try:
            child.start()
        finally:
            sender.close()  # the child holds the only writer: its exit ends the pipe
        self.child = child
        deadline = time.monotonic() + self.startup_grace_s
        try:
            while not self._stop.is_set():
                if receiver.poll(min(0.5, max(0.0, deadline - time.monotonic()))):
                    try:
                        payload = receiver.recv_bytes()
                    except (EOFError, OSError):
                        child.join(5)
                        return f"SUMO exited (exit code {child.exitcode})"
                    snapshot = Snapshot.from_bytes(payload)
                    self.bus.publish(snapshot)
                    self.last_seq, self.published, self.publishing = int(snapshot.seq), self.published + 1, True
                    deadline = time.monotonic() + self.hang_limit_s
                elif not child.is_alive():
                    return f"SUMO exited (exit code {child.exitcode})"
                elif time.monotonic() >= deadline:
                    return f"SUMO sent no snapshot for {self.hang_limit_s if self.publishing else self.startup_grace_s:g} s (hung)"
            return "stopped"
        finally:
            receiver.close()
            if child.is_alive():
                child.kill()
            child.join(5)

    def stop(self, timeout: float = 15.0) -> None:
        """Stop supervising and kill the child."""
        self._stop.set()
        child = self.child
        if child is not None and child.is_alive():
            child.kill()
        if self._thread.is_alive():
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("the bridge supervisor did not stop within %.0f s", timeout)
