"""Model bundles through the API (operator role): upload, list, get, activate, roll back, delete, and refusals."""

from __future__ import annotations

import io
import pickle
import zipfile
from typing import Any

import pytest

from service.deps import get_watcher
from test_api_common import (  # noqa: F401  (fixtures)
    OPERATOR,
    UNBOUND,
    Api,
    Patched,
    api,
    api_factory,
    assert_problem,
    bundles,
    network,
    provides,
    replace_member,
    route_body,
    shipped_dir,
    store,
)


def serving(api: Api) -> list[str]:
    return [m.ref for m in api.resources.watcher.current.models]


def test_upload_list_get_activate_rollback_delete(api: Api, bundles: Any) -> None:
    client = api.client
    assert serving(api) == ["generic@1"]  # the shipped bundle, activated at start
    upload = client.post("/v1/models", content=bundles.generic_v2, headers={**OPERATOR, "content-type": "application/zip"})
    assert upload.status_code == 201, upload.text
    model = upload.json()
    assert model["ref"] == "generic@2" and model["active"] is False and model["kind"] == "generic"
    assert_problem(client.post("/v1/models", content=bundles.generic_v2, headers=OPERATOR), 409)
    listed = {m["ref"]: m for m in client.get("/v1/models", headers=OPERATOR).json()}
    assert set(listed) == {"generic@1", "generic@2"} and listed["generic@1"]["active"] and listed["generic@1"]["serving"]

    activated = client.post("/v1/models/generic/activate", headers=OPERATOR)  # newest version by default
    assert activated.json() == {"id": "generic", "active_version": 2, "previous_version": 1}
    assert serving(api) == ["generic@2"]  # this worker swapped at once
    assert client.post("/v1/routes", json=route_body(api), headers=UNBOUND).json()["model"]["version"] == 2
    detail = client.get("/v1/models/generic", headers=OPERATOR).json()
    assert detail["active_version"] == 2 and detail["previous_version"] == 1 and len(detail["versions"]) == 2
    assert client.get("/v1/models/generic?version=1", headers=OPERATOR).json()["versions"][0]["version"] == 1

    rolled = client.post("/v1/models/generic/rollback", headers=OPERATOR).json()
    assert rolled == {"id": "generic", "active_version": 1, "previous_version": 2}
    assert serving(api) == ["generic@1"]
    assert client.post("/v1/models/generic/activate?version=2", headers=OPERATOR).status_code == 200

    assert client.delete("/v1/models/generic?version=2", headers=OPERATOR).status_code == 204
    assert serving(api) == []  # the active version is gone: not ready, routes 503
    assert_problem(client.get("/readyz"), 503)
    assert_problem(client.post("/v1/routes", json=route_body(api), headers=UNBOUND), 503)
    assert client.post("/v1/models/generic/activate?version=1", headers=OPERATOR).status_code == 200
    assert client.delete("/v1/models/generic", headers=OPERATOR).status_code == 204
    assert client.get("/v1/models", headers=OPERATOR).json() == []
    assert_problem(client.get("/v1/models/generic", headers=OPERATOR), 404)
    assert_problem(client.post("/v1/models/generic/rollback", headers=OPERATOR), 409)
    assert_problem(client.delete("/v1/models/generic", headers=OPERATOR), 404)


def test_upload_with_activate_and_a_preference_model(api: Api, bundles: Any) -> None:
    response = api.client.post("/v1/models?activate=true", content=bundles.preference_a, headers=OPERATOR)
    assert response.status_code == 201 and response.json()["active"] is True
    assert sorted(serving(api)) == ["dpm-a@1", "generic@1"]
    assert api.client.post("/v1/models/dpm-a/deactivate", headers=OPERATOR).status_code == 204
    assert serving(api) == ["generic@1"]


def pickle_weights(archive: bytes) -> bytes:
    return replace_member(archive, "weights.safetensors", pickle.dumps({"w": [1.0, 2.0]}))


def test_malicious_and_corrupt_bundles_are_refused_and_change_nothing(api: Api, bundles: Any) -> None:
    client = api.client
    before = client.get("/v1/models", headers=OPERATOR).json()
    truncated = bundles.generic_v2[: len(bundles.generic_v2) // 2]
    extra = io.BytesIO()
    with zipfile.ZipFile(extra, "w") as zf, zipfile.ZipFile(io.BytesIO(bundles.generic_v2)) as src:
        for name in src.namelist():
            zf.writestr(name, src.read(name))
        zf.writestr("payload.pkl", pickle.dumps(print))
    cases = {
        "pickle weights": (pickle_weights(bundles.generic_v2), "pickle"),
        "extra pickle member": (extra.getvalue(), "unexpected members"),
        "not a zip": (b"PK\x03\x04 definitely not a zip archive", "zip"),
        "truncated zip": (truncated, "bundle is not a zip archive"),  # the central directory is at the end
        "wrong network": (bundles.other_network, "network"),
        "bad manifest": (replace_member(bundles.generic_v2, "manifest.json", b'{"format_version": 1}'), "manifest"),
    }
    for name, (payload, words) in cases.items():
        problem = assert_problem(client.post("/v1/models?activate=true", content=payload, headers=OPERATOR), 422)
        assert problem["type"] == "/problems/bad-bundle", name
        assert words in problem["detail"], (name, problem["detail"])
    assert client.get("/v1/models", headers=OPERATOR).json() == before
    assert serving(api) == ["generic@1"]
    assert client.post("/v1/routes", json=route_body(api), headers=UNBOUND).status_code == 200


def test_an_activation_that_cannot_serve_leaves_the_old_model(api: Api, bundles: Any, tmp_path: Any) -> None:
    from models.bundle import load_bundle_bytes
    from test_api_common import bundle_bytes

    other_generic = bundle_bytes(api.network.fingerprint, bundle_id="generic-b", seed=5, tmp=tmp_path)
    assert load_bundle_bytes(other_generic).manifest.kind == "generic"
    assert api.client.post("/v1/models", content=other_generic, headers=OPERATOR).status_code == 201
    problem = assert_problem(api.client.post("/v1/models/generic-b/activate", headers=OPERATOR), 422)
    assert "more than one generic" in problem["detail"]
    assert serving(api) == ["generic@1"]
    assert api.client.get("/v1/models/generic-b", headers=OPERATOR).json()["active_version"] is None


def test_an_upload_whose_activation_fails_is_not_kept(api: Api, bundles: Any, tmp_path: Any) -> None:
    from test_api_common import bundle_bytes

    other_generic = bundle_bytes(api.network.fingerprint, bundle_id="generic-b", seed=5, tmp=tmp_path)
    problem = assert_problem(api.client.post("/v1/models?activate=true", content=other_generic, headers=OPERATOR), 422)
    assert "more than one generic" in problem["detail"]
    assert serving(api) == ["generic@1"]
    # Refused, so not stored: the bundle is gone and the same upload is accepted again (no 409).
    assert_problem(api.client.get("/v1/models/generic-b", headers=OPERATOR), 404)
    assert [m["ref"] for m in api.client.get("/v1/models", headers=OPERATOR).json()] == ["generic@1"]
    retry = api.client.post("/v1/models", content=other_generic, headers=OPERATOR)
    assert retry.status_code == 201, retry.text


def test_an_upload_activated_in_the_registry_is_kept_when_only_the_refresh_fails(api: Api, bundles: Any) -> None:
    from service.errors import StoreUnavailableError

    async def refresh_fails() -> None:
        raise StoreUnavailableError("redis went away after the swap")

    api.app.dependency_overrides[get_watcher] = provides(Patched(api.resources.watcher, refresh=refresh_fails))
    assert_problem(api.client.post("/v1/models?activate=true", content=bundles.preference_a, headers=OPERATOR), 503)
    del api.app.dependency_overrides[get_watcher]
    # The swap went through, so other workers serve it: deleting it would leave dpm-a with nothing active.
    assert api.client.get("/v1/models/dpm-a", headers=OPERATOR).json()["active_version"] == 1


def test_models_need_an_operator_key(api: Api, bundles: Any) -> None:
    assert_problem(api.client.get("/v1/models"), 401)
    assert_problem(api.client.get("/v1/models", headers=UNBOUND), 403)
    assert_problem(api.client.post("/v1/models", content=bundles.generic_v2, headers=UNBOUND), 403)
    assert_problem(api.client.post("/v1/models/generic/activate", headers={"Authorization": "Bearer wrong-key-000000000000"}), 401)


# Redis only: the memory registry lives and dies with its process, so it cannot lose its data under a running worker.
@pytest.mark.parametrize("store", ["redis"], indirect=True)
def test_a_registry_that_loses_its_data_never_empties_the_serving_models_and_is_reseeded(api_factory: Any, bundles: Any) -> None:
    api: Api = api_factory()
    watcher = api.resources.watcher
    uploaded = api.client.post("/v1/models?activate=true", content=bundles.preference_a, headers={**OPERATOR, "Content-Type": "application/zip"})
    assert uploaded.status_code == 201, uploaded.text
    api.client.portal.call(watcher.refresh)  # type: ignore[union-attr]
    assert {m.manifest.id for m in watcher.current.models} == {"generic", "dpm-a"}
    before = watcher.generation
    assert before is not None and before >= 2

    async def wipe() -> None:
        # What a Redis restart without persistence leaves: no key of this node at all.
        client = api.resources.stores.registry._backend.client
        async for key in client.scan_iter(match=f"edgeroute:{api.resources.settings.state_namespace}:*"):
            await client.delete(key)

    api.client.portal.call(wipe)  # type: ignore[union-attr]
    api.client.portal.call(watcher.refresh)  # type: ignore[union-attr]
    # The shipped generic bundle is back and active; the set is never the empty one.
    assert [m.manifest.id for m in watcher.current.models] == ["generic"]
    assert api.client.get("/v1/models", headers=OPERATOR).json()[0]["id"] == "generic"
    assert api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR).status_code == 200
    assert watcher.generation is not None and watcher.generation < before  # the store's new count is followed
