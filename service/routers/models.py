"""Model bundles (operator role): upload, list, read, activate, roll back, deactivate, delete.

Every bundle passes ``RegistryWatcher.vet`` before it is stored and again before it is activated:
the loader's checks (a zip of exactly a JSON manifest and safetensors weights, no pickle, the
manifest schema, tensor shapes, this node's network fingerprint and feature spec) and a smoke
inference on this node's network. The set of models that would serve after an activation is also
built before the registry is touched, so an activation that cannot serve (a second generic bundle,
say) is refused and the old models keep serving. The swap itself is the registry's atomic
``activate``; the previous version is kept for ``rollback``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Annotated, Any

from fastapi import APIRouter, Path as PathParam, Query, Request, Response
from fastapi.responses import JSONResponse

from service.deps import OperatorAuth, RegistryDep, WatcherDep
from service.registry_watcher import RegistryWatcher
from service.errors import ProblemError
from service.schemas import ActivationPublic, ModelIdPublic, ModelPublic
from service.stores.base import BundleRecord, BundleRegistry

log = logging.getLogger("edgeroute.service.models")

router = APIRouter(prefix="/v1", tags=["models"])

BundleIdPath = Annotated[str, PathParam(pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$", description="bundle id (the manifest's id)")]
VersionQuery = Annotated[int | None, Query(ge=1, le=2**31 - 1, description="a version of the bundle; the default depends on the call")]


def model_public(record: BundleRecord, active: dict[str, int], serving: set[str]) -> dict[str, Any]:
    manifest = record.manifest
    return {
        "id": record.bundle_id,
        "version": record.version,
        "ref": record.ref,
        "kind": manifest.get("kind", ""),
        "sha256": record.sha256,
        "uploaded_at": record.uploaded_at,
        "active": active.get(record.bundle_id) == record.version,
        "serving": record.ref in serving,
        "attribute_vector": manifest.get("attribute_vector"),
        "priorities": list(manifest.get("priorities", ())),
        "reward_weights": manifest.get("reward_weights", {}),
        "k": int(manifest.get("k", 0)),
        "training": manifest.get("training", {}),
    }


def _serving(watcher: RegistryWatcher) -> set[str]:
    return {m.ref for m in watcher.current.models}


async def _record(registry: BundleRegistry, bundle_id: str, version: int | None) -> BundleRecord:
    record = await registry.get(bundle_id, version)
    if record is None:
        which = f"{bundle_id}@{version}" if version is not None else bundle_id
        raise ProblemError(404, f"no bundle {which} in the registry; GET /v1/models lists them", slug="not-found")
    return record


async def activate_checked(registry: BundleRegistry, watcher: RegistryWatcher, bundle_id: str, version: int) -> dict[str, Any]:
    """Vet the archive, build the set that would serve, then swap atomically and refresh this worker."""
    archive = await registry.archive(bundle_id, version)
    if archive is None:
        raise ProblemError(404, f"no archive of bundle {bundle_id}@{version} in the registry", slug="not-found")
    await asyncio.to_thread(watcher.vet, archive)
    await watcher.prospective(bundle_id, version)
    previous = await registry.activate(bundle_id, version)
    await watcher.refresh()
    return {"id": bundle_id, "active_version": version, "previous_version": previous}


async def _remove_unactivated(registry: BundleRegistry, bundle_id: str, version: int) -> None:
    """Delete a just-uploaded version whose activation failed, unless the swap itself went through.

    An activation can fail after the registry swapped (refreshing this worker, say); the version
    then serves on every worker that polls the registry, and deleting it would leave its id with
    no active version at all, so it is kept.
    """
    try:
        if (await registry.active()).get(bundle_id) == version:
            return
        await registry.delete(bundle_id, version)
    except Exception:
        log.exception("could not remove bundle %s@%s after its activation failed", bundle_id, version)


@router.post(
    "/models", status_code=201, response_model=ModelPublic, summary="Upload a model bundle",
    openapi_extra={"requestBody": {"required": True, "content": {
        "application/zip": {"schema": {"type": "string", "format": "binary", "minLength": 1}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary", "minLength": 1}},
    }}},
)  # fmt: skip
async def upload_model(
    request: Request,
    principal: OperatorAuth,
    registry: RegistryDep,
    watcher: WatcherDep,
    activate: Annotated[bool, Query(description="activate it right after the upload")] = False,
) -> Any:
    """The body is the bundle archive (``application/zip`` or ``application/octet-stream``)."""
    archive = await request.body()
    if not archive:
        raise ProblemError(422, "the upload is empty; send the .bundle file as the request body", slug="bad-bundle")
    bundle, _model = await asyncio.to_thread(watcher.vet, archive)
    manifest = bundle.manifest
    record = BundleRecord(
        bundle_id=manifest.id,
        version=manifest.version,
        manifest=json.loads(manifest.model_dump_json()),
        sha256=bundle.sha256,
        uploaded_at=time.time(),
    )
    await registry.add(record, archive)
    if activate:
        try:
            await activate_checked(registry, watcher, manifest.id, manifest.version)
        except Exception:
            # The client hears that the upload failed, so it must not stay stored: a retry would
            # then meet a 409 for a bundle it was told was refused.
            await _remove_unactivated(registry, manifest.id, manifest.version)
            raise
    stored = await registry.get(manifest.id, manifest.version) or record
    body = model_public(stored, await registry.active(), _serving(watcher))
    return JSONResponse(ModelPublic(**body).model_dump(), status_code=201, headers={"Location": f"/v1/models/{manifest.id}?version={manifest.version}"})


@router.get("/models", response_model=list[ModelPublic], summary="List every uploaded bundle version")
async def list_models(principal: OperatorAuth, registry: RegistryDep, watcher: WatcherDep) -> list[dict[str, Any]]:
    active = await registry.active()
    serving = _serving(watcher)
    return [model_public(r, active, serving) for r in await registry.list()]


@router.get("/models/{bundle_id}", response_model=ModelIdPublic, summary="Read one bundle id and its versions")
async def get_model(
    bundle_id: BundleIdPath, principal: OperatorAuth, registry: RegistryDep, watcher: WatcherDep, version: VersionQuery = None
) -> dict[str, Any]:
    records = [r for r in await registry.list() if r.bundle_id == bundle_id and (version is None or r.version == version)]
    if not records:
        which = f"{bundle_id}@{version}" if version is not None else bundle_id
        raise ProblemError(404, f"no bundle {which} in the registry; GET /v1/models lists them", slug="not-found")
    active = await registry.active()
    serving = _serving(watcher)
    return {
        "id": bundle_id,
        "active_version": active.get(bundle_id),
        "previous_version": await registry.previous(bundle_id),
        "versions": [model_public(r, active, serving) for r in records],
    }


@router.post("/models/{bundle_id}/activate", response_model=ActivationPublic, summary="Activate a version (default: the newest)")
async def activate_model(
    bundle_id: BundleIdPath, principal: OperatorAuth, registry: RegistryDep, watcher: WatcherDep, version: VersionQuery = None
) -> dict[str, Any]:
    if version is None:
        versions = [r.version for r in await registry.list() if r.bundle_id == bundle_id]
        if not versions:
            raise ProblemError(404, f"no bundle {bundle_id} in the registry; upload it first (POST /v1/models)", slug="not-found")
        version = max(versions)
    await _record(registry, bundle_id, version)
    return await activate_checked(registry, watcher, bundle_id, version)


@router.post("/models/{bundle_id}/rollback", response_model=ActivationPublic, summary="Re-activate the previously active version")
async def rollback_model(bundle_id: BundleIdPath, principal: OperatorAuth, registry: RegistryDep, watcher: WatcherDep) -> dict[str, Any]:
    previous = await registry.previous(bundle_id)
    if previous is None:
        raise ProblemError(409, f"bundle {bundle_id} has no previous version to roll back to", slug="no-previous-version")
    return await activate_checked(registry, watcher, bundle_id, previous)


@router.post("/models/{bundle_id}/deactivate", status_code=204, summary="Stop serving a bundle id (kept in the registry)")
async def deactivate_model(bundle_id: BundleIdPath, principal: OperatorAuth, registry: RegistryDep, watcher: WatcherDep) -> Response:
    await _record(registry, bundle_id, None)
    await watcher.prospective(bundle_id, None)
    await registry.deactivate(bundle_id)
    await watcher.refresh()
    return Response(status_code=204)


@router.delete("/models/{bundle_id}", status_code=204, summary="Delete a version, or every version of an id")
async def delete_model(
    bundle_id: BundleIdPath, principal: OperatorAuth, registry: RegistryDep, watcher: WatcherDep, version: VersionQuery = None
) -> Response:
    """Deleting the active version stops serving it (the node is not ready without a generic model)."""
    if not await registry.delete(bundle_id, version):
        which = f"{bundle_id}@{version}" if version is not None else bundle_id
        raise ProblemError(404, f"no bundle {which} in the registry", slug="not-found")
    await watcher.refresh()
    return Response(status_code=204)
