"""Driver profiles through the API: explicit preferences CRUD and trajectory uploads."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from test_api_common import (  # noqa: F401  (fixtures)
    ALICE,
    OPERATOR,
    PREFERENCE_A,
    UNBOUND,
    Api,
    api,
    api_factory,
    assert_problem,
    bundles,
    clean_env,
    jsonl,
    network,
    route_body,
    shipped_dir,
    store,
)

from models.snapshot import Snapshot

HEADER = "timestamp,longitudinal_position,lateral_position,longitudinal_acceleration,lateral_acceleration,time_headway,longitudinal_speed,edge,occupancy,trip"


def history_rows(api: Api, trips: int) -> list[dict[str, Any]]:
    """A calm driver driving one planned route ``trips`` times, sampled at 1 Hz."""
    route = api.client.post("/v1/routes", json=route_body(api), headers=OPERATOR).json()["route"]["edges"]
    net = api.network
    rows: list[dict[str, Any]] = []
    t = 0.0
    for trip in range(trips):
        for edge in route:
            length = float(net.length[net.edge_index[edge]])
            position = 0.0
            while position < length:
                rows.append(
                    {
                        "timestamp": t, "longitudinal_position": round(position, 2), "lateral_position": 0.05,
                        "longitudinal_acceleration": 0.2, "lateral_acceleration": 0.1, "time_headway": 2.5,
                        "longitudinal_speed": 8.0, "edge": edge, "occupancy": 0.05, "trip": f"t{trip}",
                    }
                )  # fmt: skip
                position += 8.0
                t += 1.0
        t += 60.0
    return rows


def as_csv(rows: list[dict[str, Any]]) -> bytes:
    fields = HEADER.split(",")
    return ("\n".join([HEADER] + [",".join(str(r[f]) for f in fields) for r in rows]) + "\n").encode()


def test_preferences_put_get_delete(api: Api) -> None:
    client = api.client
    assert_problem(client.get("/v1/drivers/alice/preferences", headers=ALICE), 404)
    put = client.put("/v1/drivers/alice/preferences", json={**PREFERENCE_A, "priorities": ["lanes", "road_type"]}, headers=ALICE)
    assert put.status_code == 200, put.text
    body = put.json()
    assert body["explicit"] == {**PREFERENCE_A, "priorities": ["lanes", "road_type"]}
    assert body["effective"] == body["explicit"] and body["derived"] is None
    assert client.get("/v1/drivers/alice/preferences", headers=OPERATOR).json()["explicit"] == body["explicit"]
    changed = client.put("/v1/drivers/alice/preferences", json={**PREFERENCE_A, "traffic": "high"}, headers=ALICE).json()
    assert changed["explicit"]["traffic"] == "high" and changed["explicit"]["priorities"] == []
    assert client.delete("/v1/drivers/alice/preferences", headers=ALICE).status_code == 204
    assert_problem(client.get("/v1/drivers/alice/preferences", headers=ALICE), 404)
    assert_problem(client.delete("/v1/drivers/alice/preferences", headers=ALICE), 404)


def test_preferences_are_validated_and_owned(api: Api) -> None:
    client = api.client
    for bad in ({**PREFERENCE_A, "lanes": "four"}, {**PREFERENCE_A, "priorities": ["speed"]}, {**PREFERENCE_A, "extra": 1},
                {k: v for k, v in PREFERENCE_A.items() if k != "traffic"}):  # fmt: skip
        assert_problem(client.put("/v1/drivers/alice/preferences", json=bad, headers=ALICE), 422)
    assert_problem(client.put("/v1/drivers/alice/preferences", json={**PREFERENCE_A, "priorities": ["lanes", "lanes"]}, headers=ALICE), 422)
    assert_problem(client.put("/v1/drivers/bob/preferences", json=PREFERENCE_A, headers=ALICE), 403)
    assert_problem(client.get("/v1/drivers/alice/preferences", headers=UNBOUND), 403)
    assert_problem(client.get("/v1/drivers/bad:id/preferences", headers=OPERATOR), 422)


def test_csv_trajectory_upload_derives_and_stores_a_profile(api: Api) -> None:
    rows = history_rows(api, trips=12)
    response = api.client.post("/v1/drivers/alice/trajectories", content=as_csv(rows), headers={**ALICE, "content-type": "text/csv"})
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["report"]["total_rows"] == len(rows) and body["report"]["format"] == "csv"
    derived = body["profile"]["derived"]
    assert derived["records"] == len(rows) and derived["traversals"] > 0
    assert set(derived["confidence"]) == {"road_type", "lanes", "complexity", "traffic"}
    assert derived["normal_share"] == 1.0  # a calm driver throughout
    # The profiler the CLI runs, and the stored profile says which method answered and from how many trips.
    assert derived["method"] == "route-choice" and derived["baseline"]["method"] == "normal-share"
    # All 12 trips drive one route: each is a choice, or is left out with its reason.
    assert derived["trips"] + sum(derived["route_choice"]["trips_left_out"].values()) == 12
    stored = api.client.get("/v1/drivers/alice/preferences", headers=ALICE).json()
    assert stored["derived"] == derived and stored["explicit"] is None
    # An explicit vector set later wins for model selection; the derived profile stays.
    both = api.client.put("/v1/drivers/alice/preferences", json=PREFERENCE_A, headers=ALICE).json()
    assert both["derived"] == derived and both["effective"]["lanes"] == "one"


def test_bad_trajectory_is_a_problem_and_stores_nothing(api: Api) -> None:
    bad = b"timestamp,edge\n1,nowhere\n"
    assert_problem(api.client.post("/v1/drivers/alice/trajectories", content=bad, headers={**ALICE, "content-type": "text/csv"}), 422)
    assert_problem(api.client.post("/v1/drivers/alice/trajectories", content=b"", headers=ALICE), 422)
    assert_problem(api.client.get("/v1/drivers/alice/preferences", headers=ALICE), 404)


def poll_until_finished(api: Api, location: str, timeout: float = 30.0) -> dict[str, Any]:
    """The job at ``location`` once it is done or failed (or as it is when ``timeout`` ran out)."""
    deadline = time.monotonic() + timeout
    while True:
        polled = api.client.get(location, headers=ALICE).json()
        if polled["status"] in ("done", "failed") or time.monotonic() > deadline:
            return polled
        time.sleep(0.1)


def test_large_jsonl_upload_answers_with_a_job(api: Api) -> None:
    rows = history_rows(api, trips=40)
    payload = jsonl(rows)
    assert len(payload) > api.resources.settings.async_upload_bytes
    response = api.client.post("/v1/drivers/alice/trajectories", content=payload, headers={**OPERATOR, "content-type": "application/x-ndjson"})
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/v1/jobs/{job['job_id']}" and job["status"] == "pending"
    polled = poll_until_finished(api, response.headers["location"])
    assert polled["status"] == "done", polled
    assert polled["report"]["total_rows"] == len(rows) and polled["report"]["format"] == "jsonl"
    derived = api.client.get("/v1/drivers/alice/preferences", headers=ALICE).json()["derived"]
    assert derived["records"] == len(rows) and derived["method"] == "route-choice"
    assert_problem(api.client.get(response.headers["location"], headers=UNBOUND), 403)
    assert_problem(api.client.get("/v1/jobs/" + "0" * 32, headers=ALICE), 404)


def test_a_finished_job_stays_pollable_and_each_of_its_states_is_written_with_the_job_ttl(
    api_factory: Any, store: str | None, monkeypatch: Any
) -> None:
    api = api_factory(job_ttl_s=3_600)
    jobs = api.resources.stores.jobs
    real_put = jobs.put
    written: list[tuple[str, str, float]] = []

    async def put(job_id: str, record: Any, ttl_s: float) -> None:
        written.append((job_id, record.status, ttl_s))
        await real_put(job_id, record, ttl_s)

    monkeypatch.setattr(jobs, "put", put)
    payload = jsonl(history_rows(api, trips=40))
    response = api.client.post("/v1/drivers/alice/trajectories", content=payload, headers={**ALICE, "content-type": "application/x-ndjson"})
    assert response.status_code == 202, response.text
    job_id, location = response.json()["job_id"], response.headers["location"]
    finished = poll_until_finished(api, location)
    assert finished["status"] == "done", finished
    assert written == [(job_id, "pending", 3_600), (job_id, "running", 3_600), (job_id, "done", 3_600)]
    # Polled again (and by an operator), the finished job answers the same record.
    for headers in (ALICE, OPERATOR):
        again = api.client.get(location, headers=headers)
        assert again.status_code == 200 and again.json() == finished
    if store is not None:  # on Redis, the job's own key carries the expiry
        import redis

        from models.keys import job_key

        client = redis.Redis.from_url(store)
        try:
            ttl = client.ttl(job_key(job_id, api.resources.settings.state_namespace))
        finally:
            client.close()
        assert 3_000 < ttl <= 3_600, ttl


def test_the_job_ttl_setting_is_bounded(clean_env: Any) -> None:
    from service.settings import Settings

    assert Settings.model_fields["job_ttl_s"].default == 86_400
    for bad in (0, 59, 31 * 86_400):
        with pytest.raises(ValueError, match="job_ttl_s"):
            Settings(job_ttl_s=bad)


def test_a_job_that_cannot_be_recorded_leaves_no_upload_behind(api: Api, monkeypatch: Any, tmp_path: Any) -> None:
    import tempfile

    from service.errors import StoreUnavailableError

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the upload is spooled
    jobs = api.resources.stores.jobs

    async def down(*args: Any, **kwargs: Any) -> None:
        raise StoreUnavailableError("redis is down")

    monkeypatch.setattr(jobs, "put", down)
    payload = jsonl(history_rows(api, trips=40))
    assert len(payload) > api.resources.settings.async_upload_bytes  # a background job
    problem = assert_problem(api.client.post("/v1/drivers/alice/trajectories", content=payload, headers={**ALICE, "content-type": "application/x-ndjson"}), 503)
    assert problem["type"] == "/problems/store-unavailable"
    assert list(tmp_path.iterdir()) == []


def test_jobs_cancelled_by_a_shutdown_are_failed_and_their_uploads_removed(api: Api, monkeypatch: Any, tmp_path: Any) -> None:
    import threading

    import service.jobs as jobs

    runner = api.resources.jobs
    portal = api.client.portal  # type: ignore[union-attr]
    release = threading.Event()

    def slow_profile(path: Any, network: Any, history: Any) -> Any:
        release.wait(30)
        raise AssertionError("the job should have been cancelled")

    monkeypatch.setattr(jobs, "profile_file", slow_profile)
    never_started, running = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    for path in (never_started, running):
        path.write_bytes(b"{}\n")
    try:
        busy = portal.call(runner.submit, "alice", running)
        deadline = time.monotonic() + 10
        while portal.call(runner.get, busy.job_id).status != "running":
            assert time.monotonic() < deadline, "the job did not start"
            time.sleep(0.02)

        async def submit_and_close() -> Any:
            # No await between the two: the second job's task is cancelled before its first step.
            job = await runner.submit("alice", never_started)
            await runner.close()
            return job

        fresh = portal.call(submit_and_close)
    finally:
        release.set()
    for job in (busy, fresh):
        record = portal.call(runner.get, job.job_id)
        assert record.status == "failed" and "shut down" in record.error, record
    assert not never_started.exists() and not running.exists()


def test_an_upload_without_occupancy_takes_traffic_from_the_nodes_record(api: Api) -> None:
    # The node keeps a row of its live state a minute of the bridge's clock; a history on that
    # clock is profiled against it, one on another clock finds no row and has no traffic source.
    rows = history_rows(api, trips=6)
    for row in rows:
        row["occupancy"] = ""
    for minute in range(int(rows[-1]["timestamp"] // 60) + 2):
        snapshot = Snapshot.free_flow(api.network, seq=api.resources.live.seq + 1, sim_time=60.0 * minute)
        snapshot.occupancy = np.full(api.network.num_edges, 0.5, np.float32)  # high traffic everywhere
        api.feed(snapshot)
    assert len(api.resources.live.history) == int(rows[-1]["timestamp"] // 60) + 2
    body = api.client.post("/v1/drivers/alice/trajectories", content=as_csv(rows), headers={**ALICE, "content-type": "text/csv"}).json()
    derived = body["profile"]["derived"]
    assert derived["traffic_source"] == "node live state"
    assert derived["counts"]["traffic"]["high"]["traversals"] == derived["traversals"] > 0
    later = [{**row, "timestamp": row["timestamp"] + 86_400.0} for row in rows]  # a day on: no row holds then
    body = api.client.post("/v1/drivers/alice/trajectories", content=as_csv(later), headers={**ALICE, "content-type": "text/csv"}).json()
    assert body["profile"]["derived"]["traffic_source"] == "none"
    assert body["profile"]["derived"]["counts"]["traffic"]["high"]["traversals"] == 0
