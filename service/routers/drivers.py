"""Driver profiles: explicit preferences (PUT/GET/DELETE) and trajectory uploads that derive them.

A stored profile is a ``ProfileRecord`` (explicit vector, derived profile, report); model
selection uses ``explicit`` when set, else a complete ``derived`` one
(``service.trips.effective_preference``). An upload is streamed to a temporary file (stopped at
``max_upload_bytes``); up to ``async_upload_bytes`` it is profiled before the answer (201), above
that the answer is 202 with a job to poll at ``GET /v1/jobs/{id}``, kept in the job store for
``Settings.job_ttl_s`` after its last write (then 404).
Design notes: docs/architecture.md#service-routers-drivers
"""

from __future__ import annotations

import asyncio
import logging
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Path as PathParam, Request, Response
from fastapi.responses import JSONResponse

from models.preferences import PreferenceVector
from service.deps import JobsDep, LiveStateDep, NetworkDep, Principal, ProfilesDep, SettingsDep, VehicleAuth
from service.errors import ProblemError
from service.jobs import profile_file, profile_public, store_derived
from service.schemas import ID_PATTERN, JobPublic, PreferencesCreate, PreferencesPublic, TrajectoryResultPublic
from service.stores.base import ProfileRecord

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


# ---- preferences --------------------------------------------------------------------------------


@router.put("/drivers/{driver_id}/preferences", response_model=PreferencesPublic, summary="Set a driver's explicit preferences")
async def put_preferences(driver_id: DriverIdPath, body: PreferencesCreate, principal: VehicleAuth, profiles: ProfilesDep) -> dict[str, Any]:
    _check_access(principal, driver_id)
    vector = PreferenceVector.from_dict(body.model_dump())  # duplicate priorities are refused here
    record = await profiles.get(driver_id) or ProfileRecord(driver_id)
    record = replace(record, explicit=vector.to_dict(), updated_at=time.time())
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
    if record is None or record.explicit is None:
        raise ProblemError(404, f"driver {driver_id!r} has no explicit preferences to remove", slug="not-found")
    if record.derived:
        await profiles.put(driver_id, replace(record, explicit=None, updated_at=time.time()))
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
    live: LiveStateDep,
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
        return JSONResponse(JobPublic(**job.to_dict()).model_dump(), status_code=202, headers={"Location": f"/v1/jobs/{job.job_id}"})
    try:
        derived, report = await asyncio.to_thread(profile_file, path, network, live.history)
    finally:
        path.unlink(missing_ok=True)
    record = await store_derived(profiles, driver_id, derived, report)
    return {"driver_id": driver_id, "report": report, "profile": profile_public(driver_id, record)}


@router.get("/jobs/{job_id}", response_model=JobPublic, summary="Poll a background profiling job")
async def get_job(job_id: JobIdPath, principal: VehicleAuth, jobs: JobsDep) -> dict[str, Any]:
    job = await jobs.get(job_id)
    if job is None:
        raise ProblemError(404, f"no job {job_id}", slug="not-found")
    _check_access(principal, job.driver_id)
    return job.to_dict()
