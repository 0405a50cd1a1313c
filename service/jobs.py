"""Background profiling of large trajectory uploads, and the profile records both paths store.

Job states are kept in the job store (``Stores.jobs``), so any worker answers a poll; every write
of a job's state gives it ``Settings.job_ttl_s`` to live.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from models.errors import EdgerouteError
from models.network import RoadNetwork
from models.profiling import profile_trajectory_file
from service.stores.base import JobRecord, ProfileRecord, ProfileStore, bounded
from service.traffic_history import TrafficHistory
from service.trips import effective_preference

if TYPE_CHECKING:  # service.deps imports this module
    from service.deps import Resources

log = logging.getLogger("edgeroute.service.jobs")


def profile_public(driver_id: str, record: ProfileRecord) -> dict[str, Any]:
    """``PreferencesPublic``'s fields of a stored profile, with the vector model selection uses."""
    effective = effective_preference(record)
    return {
        "driver_id": driver_id,
        "explicit": record.explicit,
        "derived": record.derived,
        "effective": None if effective is None else effective.to_dict(),
        "updated_at": float(record.updated_at),
    }


def profile_file(path: Path, network: RoadNetwork, history: TrafficHistory | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Profile an uploaded file against the node's traffic record (``TrafficHistory``), which a
    history timed on another clock does not meet; its own occupancy column is used then."""
    traffic = history.log() if history is not None else None
    profile, report = profile_trajectory_file(path, network, traffic)
    return profile.to_dict(), report.to_dict()


async def store_derived(profiles: ProfileStore, driver_id: str, derived: dict[str, Any], report: dict[str, Any]) -> ProfileRecord:
    """Store a profile derived from trajectories, keeping the driver's explicit vector."""
    record = await profiles.get(driver_id) or ProfileRecord(driver_id)
    record = replace(record, derived=derived, report=report, updated_at=time.time())
    await profiles.put(driver_id, record)
    return record


class JobRunner:
    """Background trajectory profiling of this worker; job states live in the job store, each
    write with the ``job_ttl_s`` setting as its lifetime."""

    def __init__(self, resources_ref: Callable[[], Resources]) -> None:
        self._resources = resources_ref
        # Each running job with what close() needs if it cancels it: the record and the upload.
        self._tasks: dict[asyncio.Task[None], tuple[JobRecord, Path]] = {}

    async def _record(self, job: JobRecord) -> None:
        """Write ``job`` (its whole state) to the job store, to expire ``job_ttl_s`` from now."""
        resources = self._resources()
        await resources.stores.jobs.put(job.job_id, job, resources.settings.job_ttl_s)

    async def submit(self, driver_id: str, path: Path) -> JobRecord:
        """Record a pending job for the upload at ``path`` and start it; the job owns the file.

        When the job cannot be recorded (the store is down) nothing will ever read the file, so it
        is removed before the error goes on.
        """
        job = JobRecord(job_id=uuid.uuid4().hex, driver_id=driver_id, status="pending", created_at=time.time())
        try:
            await self._record(job)
            task = asyncio.create_task(self._run(job, path), name=f"profile-{job.job_id}")
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        self._tasks[task] = (job, path)
        task.add_done_callback(lambda done: self._tasks.pop(done, None))
        return job

    async def _run(self, job: JobRecord, path: Path) -> None:
        resources = self._resources()
        profiles = resources.stores.profiles
        try:
            await self._record(replace(job, status="running"))
            derived, report = await asyncio.to_thread(profile_file, path, resources.network, resources.live.history)
            record = await store_derived(profiles, job.driver_id, derived, report)
            done = replace(job, status="done", finished_at=time.time(), report=report, profile=profile_public(job.driver_id, record))
            await self._record(done)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            message = str(exc) if isinstance(exc, EdgerouteError) else "profiling failed unexpectedly; see the server log"
            if not isinstance(exc, EdgerouteError):
                log.exception("trajectory job %s failed", job.job_id)
            try:
                await self._record(replace(job, status="failed", finished_at=time.time(), error=message))
            except Exception:
                log.exception("could not record the failure of trajectory job %s", job.job_id)
        finally:
            path.unlink(missing_ok=True)

    async def get(self, job_id: str) -> JobRecord | None:
        return await self._resources().stores.jobs.get(job_id)

    async def close(self) -> None:
        """Cancel the running jobs; record each as failed and remove its upload."""
        cancelled = dict(self._tasks)
        for task in cancelled:
            task.cancel()
        if not cancelled:
            return
        await asyncio.gather(*cancelled, return_exceptions=True)
        resources = self._resources()
        for task, (job, path) in cancelled.items():
            if not task.cancelled():
                continue  # it finished on its own before the cancellation reached it
            # A task cancelled before its first step never ran _run's finally.
            path.unlink(missing_ok=True)
            failed = replace(job, status="failed", finished_at=time.time(), error="the server shut down before this job finished; upload the file again")
            try:
                await bounded(self._record(failed), 2 * resources.settings.redis_timeout_s)
            except Exception as exc:  # best effort: the stores may be the reason for the shutdown
                log.warning("could not record trajectory job %s as cancelled: %s", job.job_id, exc)
