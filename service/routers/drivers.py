"""Driver profiles: explicit preferences (PUT/GET/DELETE) and trajectory uploads that derive them.

A stored profile is ``{"driver_id", "explicit", "derived", "report", "updated_at"}``: ``explicit``
is a preference vector the driver set (``PreferenceVector.to_dict``), ``derived`` the profile the
classifier identified from uploaded trajectories (``DriverProfile.to_dict``, with its confidences)
and ``report`` the parse report of that upload. Model selection uses the explicit vector when there
is one, else a complete derived one (see ``routes.effective_preference``).

A trajectory upload is streamed to a temporary file as it arrives (the body-size middleware stops
it at ``max_upload_bytes``). Up to ``async_upload_bytes`` it is profiled before the answer (201);
above, the answer is 202 with a job to poll at ``GET /v1/jobs/{id}``. Job states are kept in the
job store (``Stores.jobs``; on Redis one key per job, ``models.keys.job_key``), so any worker can
answer the poll, and every write of a job's state gives it ``Settings.job_ttl_s`` (a day by default)
to live: a finished job stays pollable that long after it ended, then its record (report and
profile included) is gone and a poll answers 404. A job that a shutdown cancels is recorded as
failed (best effort), so a poll does not see it running forever.
"""

from __future__ import annotations

import asyncio
import logging
import os
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Path as PathParam, Request, Response
from fastapi.responses import JSONResponse

from models.errors import EdgerouteError
from models.network import RoadNetwork
from models.preferences import PreferenceVector
from models.profiling import profile_trajectory_file
from service.deps import JobsDep, NetworkDep, Principal, ProfilesDep, Resources, SettingsDep, VehicleAuth
from service.errors import ProblemError
from service.routers.routes import effective_preference
from service.schemas import ID_PATTERN, JobPublic, PreferencesCreate, PreferencesPublic, TrajectoryResultPublic
from service.stores.base import ProfileStore, bounded

log = logging.getLogger("edgeroute.service.drivers")

router = APIRouter(prefix="/v1", tags=["drivers"])

DriverIdPath = Annotated[str, PathParam(pattern=ID_PATTERN, description="driver id")]
JobIdPath = Annotated[str, PathParam(pattern=r"^[0-9a-f]{32}$", description="job id")]

_SUFFIX_BY_TYPE = {
    "text/csv": ".csv",
    "application/csv": ".csv",
    "application/x-ndjson": ".jsonl",
    "application/ndjson": ".jsonl",
    "application/jsonl": ".jsonl",
    "application/json-lines": ".jsonl",
    "application/x-jsonlines": ".jsonl",
}


def _check_access(principal: Principal, driver_id: str) -> None:
    if not principal.may_access_driver(driver_id):
        raise ProblemError(403, f"this key may not access driver {driver_id!r}: vehicle keys reach only their own driver", slug="forbidden")


def profile_public(driver_id: str, record: dict[str, Any]) -> dict[str, Any]:
    effective = effective_preference(record)
    return {
        "driver_id": driver_id,
        "explicit": record.get("explicit"),
        "derived": record.get("derived"),
        "effective": None if effective is None else effective.to_dict(),
        "updated_at": float(record.get("updated_at", 0.0)),
    }


def _profile(path: Path, network: RoadNetwork) -> tuple[dict[str, Any], dict[str, Any]]:
    profile, report = profile_trajectory_file(path, network)
    return profile.to_dict(), report.to_dict()


async def _store_derived(profiles: ProfileStore, driver_id: str, derived: dict[str, Any], report: dict[str, Any]) -> dict[str, Any]:
    record = await profiles.get(driver_id) or {"driver_id": driver_id, "explicit": None}
    record.update(derived=derived, report=report, updated_at=time.time())
    await profiles.put(driver_id, record)
    return record


class JobRunner:
    """Background trajectory profiling of this worker; job states live in the job store, each
    write with the ``job_ttl_s`` setting as its lifetime."""

    def __init__(self, resources_ref: Callable[[], Resources]) -> None:
        self._resources = resources_ref
        # Each running job with what close() needs if it cancels it: the record and the upload.
        self._tasks: dict[asyncio.Task[None], tuple[dict[str, Any], Path]] = {}

    async def _record(self, job: dict[str, Any]) -> None:
        """Write ``job`` (its whole state) to the job store, to expire ``job_ttl_s`` from now."""
        resources = self._resources()
        await resources.stores.jobs.put(job["job_id"], job, resources.settings.job_ttl_s)

    async def submit(self, driver_id: str, path: Path) -> dict[str, Any]:
        """Record a pending job for the upload at ``path`` and start it; the job owns the file.

        When the job cannot be recorded (the store is down) nothing will ever read the file, so it
        is removed before the error goes on.
        """
        job: dict[str, Any] = {"job_id": uuid.uuid4().hex, "driver_id": driver_id, "status": "pending", "created_at": time.time()}
        try:
            await self._record(job)
            task = asyncio.create_task(self._run(job, path), name=f"profile-{job['job_id']}")
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        self._tasks[task] = (job, path)
        task.add_done_callback(lambda done: self._tasks.pop(done, None))
        return job

    async def _run(self, job: dict[str, Any], path: Path) -> None:
        resources = self._resources()
        profiles = resources.stores.profiles
        try:
            await self._record({**job, "status": "running"})
            derived, report = await asyncio.to_thread(_profile, path, resources.network)
            record = await _store_derived(profiles, job["driver_id"], derived, report)
            done = {**job, "status": "done", "finished_at": time.time(), "report": report, "profile": profile_public(job["driver_id"], record)}
            await self._record(done)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            message = str(exc) if isinstance(exc, EdgerouteError) else "profiling failed unexpectedly; see the server log"
            if not isinstance(exc, EdgerouteError):
                log.exception("trajectory job %s failed", job["job_id"])
            try:
                await self._record({**job, "status": "failed", "finished_at": time.time(), "error": message})
            except Exception:
                log.exception("could not record the failure of trajectory job %s", job["job_id"])
        finally:
            path.unlink(missing_ok=True)

    async def get(self, job_id: str) -> dict[str, Any] | None:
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
            failed = {**job, "status": "failed", "finished_at": time.time(), "error": "the server shut down before this job finished; upload the file again"}
            try:
                await bounded(self._record(failed), 2 * resources.settings.redis_timeout_s)
            except Exception as exc:  # best effort: the stores may be the reason for the shutdown
                log.warning("could not record trajectory job %s as cancelled: %s", job["job_id"], exc)


# ---- preferences --------------------------------------------------------------------------------


@router.put("/drivers/{driver_id}/preferences", response_model=PreferencesPublic, summary="Set a driver's explicit preferences")
async def put_preferences(driver_id: DriverIdPath, body: PreferencesCreate, principal: VehicleAuth, profiles: ProfilesDep) -> dict[str, Any]:
    _check_access(principal, driver_id)
    vector = PreferenceVector.from_dict(body.model_dump())  # duplicate priorities are refused here
    record = await profiles.get(driver_id) or {"driver_id": driver_id, "derived": None}
    record.update(explicit=vector.to_dict(), updated_at=time.time())
    await profiles.put(driver_id, record)
    return profile_public(driver_id, record)


@router.get("/drivers/{driver_id}/preferences", response_model=PreferencesPublic, summary="Read a driver's profile")
async def get_preferences(driver_id: DriverIdPath, principal: VehicleAuth, profiles: ProfilesDep) -> dict[str, Any]:
    _check_access(principal, driver_id)
    record = await profiles.get(driver_id)
    if record is None:
        raise ProblemError(404, f"driver {driver_id!r} has no stored profile; PUT preferences or POST trajectories first", slug="not-found")
    return profile_public(driver_id, record)


@router.delete("/drivers/{driver_id}/preferences", status_code=204, summary="Remove a driver's explicit preferences")
async def delete_preferences(driver_id: DriverIdPath, principal: VehicleAuth, profiles: ProfilesDep) -> Response:
    """Removes the explicit vector; a profile derived from trajectories stays (and then serves)."""
    _check_access(principal, driver_id)
    record = await profiles.get(driver_id)
    if record is None or record.get("explicit") is None:
        raise ProblemError(404, f"driver {driver_id!r} has no explicit preferences to remove", slug="not-found")
    if record.get("derived"):
        record.update(explicit=None, updated_at=time.time())
        await profiles.put(driver_id, record)
    else:
        await profiles.delete(driver_id)
    return Response(status_code=204)


# ---- trajectories -------------------------------------------------------------------------------


async def _spool(request: Request) -> tuple[Path, int]:
    """Stream the body to a temporary file named by its type (so the parser picks the format)."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    suffix = _SUFFIX_BY_TYPE.get(media, "")
    fd, name = tempfile.mkstemp(prefix="edgeroute-trajectory-", suffix=suffix)
    path = Path(name)
    size = 0
    try:
        with os.fdopen(fd, "wb") as fh:
            async for chunk in request.stream():
                size += len(chunk)
                fh.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path, size


@router.post(
    "/drivers/{driver_id}/trajectories",
    status_code=201,
    response_model=TrajectoryResultPublic,
    responses={202: {"model": JobPublic, "description": "a large upload, profiled in the background"}},
    summary="Upload a driving history (CSV or JSON Lines) and derive the driver's profile",
    openapi_extra={"requestBody": {"required": True, "content": {
        "text/csv": {"schema": {"type": "string", "minLength": 1}},
        "application/x-ndjson": {"schema": {"type": "string", "minLength": 1}},
    }}},
)  # fmt: skip
async def upload_trajectories(
    driver_id: DriverIdPath,
    request: Request,
    principal: VehicleAuth,
    settings: SettingsDep,
    network: NetworkDep,
    profiles: ProfilesDep,
    jobs: JobsDep,
) -> Any:
    """The body is the file itself: ``text/csv`` or ``application/x-ndjson`` (else sniffed)."""
    _check_access(principal, driver_id)
    path, size = await _spool(request)
    if size == 0:
        path.unlink(missing_ok=True)
        raise ProblemError(422, "the upload is empty; send the trajectory file as the request body", slug="bad-trajectory")
    if size > settings.async_upload_bytes:
        job = await jobs.submit(driver_id, path)
        return JSONResponse(JobPublic(**job).model_dump(), status_code=202, headers={"Location": f"/v1/jobs/{job['job_id']}"})
    try:
        derived, report = await asyncio.to_thread(_profile, path, network)
    finally:
        path.unlink(missing_ok=True)
    record = await _store_derived(profiles, driver_id, derived, report)
    return {"driver_id": driver_id, "report": report, "profile": profile_public(driver_id, record)}


@router.get("/jobs/{job_id}", response_model=JobPublic, summary="Poll a background profiling job")
async def get_job(job_id: JobIdPath, principal: VehicleAuth, jobs: JobsDep) -> dict[str, Any]:
    job = await jobs.get(job_id)
    if job is None:
        raise ProblemError(404, f"no job {job_id}", slug="not-found")
    _check_access(principal, job["driver_id"])
    return job
