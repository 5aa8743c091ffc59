"""The HTTP contract, driven in process on SQLite and PostgreSQL."""

from __future__ import annotations

import time

import pytest
from sqlalchemy import func, select

from service import campaigns, idempotency
from service.models import BeliefSnapshot, Experiment, IdempotencyRecord, Observation
from service.schemas import ProposalRequest
from service.security import ENV_ADMIN_ID
from tests.service.conftest import ADMIN, campaign_body, make_campaign, make_key, propose, space


def _counts(db) -> tuple[int, int]:
    with db.read() as session:
        return (
            session.scalar(select(func.count()).select_from(Experiment)),
            session.scalar(select(func.count()).select_from(Observation)),
        )


def test_campaign_propose_observe_out_of_order_then_belief(client):
    campaign = make_campaign(client)
    assert campaign["version"] == 0 and campaign["counts"]["pending"] == 0
    batch = propose(client, campaign["id"], 4)
    assert len({e["id"] for e in batch}) == 4
    assert all(
        e["status"] == "pending" and 280 <= e["parameters"]["temperature"] <= 400 for e in batch
    )
    results = [{"experiment_id": batch[i]["id"], "value": float(i)} for i in (2, 0, 3)]
    results.append({"experiment_id": batch[1]["id"], "failed": True})
    results.append(
        {"parameters": {"temperature": 300.0, "cycles": 3, "solvent": "dmso"}, "value": 9.0}
    )
    response = client.post(
        f"/v1/campaigns/{campaign['id']}/observations",
        headers=ADMIN,
        json={"observations": results},
    )
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["step"] == 4 and [a["seq"] for a in body["observations"]] == [1, 2, 3, 4, 5]
    assert [a["status"] for a in body["observations"]] == ["completed"] * 3 + [
        "failed",
        "completed",
    ]
    at = '[{"temperature": 350, "cycles": 2, "solvent": "water"}]'
    belief = client.get(
        f"/v1/campaigns/{campaign['id']}/belief", headers=ADMIN, params={"at": at}
    ).json()
    assert belief["step"] == 4 and len(belief["predictions"]) == 1
    history = client.get(f"/v1/campaigns/{campaign['id']}/history", headers=ADMIN).json()
    assert [h["experiment_id"] for h in history["observations"][:3]] == [
        batch[i]["id"] for i in (2, 0, 3)
    ]
    assert [h["belief"]["step"] for h in history["observations"]] == [1, 2, 3, 3, 4]
    shown = client.get(f"/v1/campaigns/{campaign['id']}", headers=ADMIN).json()
    assert shown["counts"] == {"pending": 0, "completed": 4, "failed": 1, "cancelled": 0}
    assert shown["best"]["value"] == 9.0 and shown["version"] == 2


def test_completed_experiment_cannot_be_completed_again(client):
    campaign = make_campaign(client)
    [experiment] = propose(client, campaign["id"], 1)
    url = f"/v1/campaigns/{campaign['id']}/observations"
    first = {"observations": [{"experiment_id": experiment["id"], "value": 1.0}]}
    assert client.post(url, headers=ADMIN, json=first).status_code == 200
    again = client.post(
        url,
        headers=ADMIN,
        json={"observations": [{"experiment_id": experiment["id"], "value": 2.0}]},
    )
    assert again.status_code == 409
    assert again.headers["content-type"].startswith("application/problem+json")
    assert again.json()["experiment"]["value"] == 1.0
    assert again.json()["field"] == "observations[0].experiment_id"


def test_idempotency_key_replays_the_first_response_and_writes_once(client, db):
    campaign = make_campaign(client)
    batch = propose(client, campaign["id"], 2)
    url = f"/v1/campaigns/{campaign['id']}/observations"
    body = {"observations": [{"experiment_id": batch[0]["id"], "value": 0.5}]}
    headers = ADMIN | {"Idempotency-Key": "robot-7-result-1"}
    first = client.post(url, headers=headers, json=body)
    counts = _counts(db)
    repeat = client.post(url, headers=headers, json=body)
    assert first.status_code == repeat.status_code == 200
    assert repeat.json() == first.json()
    assert _counts(db) == counts
    other = {"observations": [{"experiment_id": batch[1]["id"], "value": 0.5}]}
    reused = client.post(url, headers=headers, json=other)
    assert reused.status_code == 422 and reused.json()["field"] == "Idempotency-Key"
    assert _counts(db) == counts


@pytest.mark.parametrize("pool", [None, 1], ids=["rolled-back", "rejected-late"])
def test_idempotent_copies_racing_write_once_and_answer_alike(client, db, monkeypatch, pool):
    """A copy of a proposal commits while the other is planning, between its read and its
    write: the late one either finds the key taken as it commits (a box) or is rejected by
    the first's write (the pool's one candidate is pending now); either way it writes
    nothing and answers as the first did."""
    campaign = make_campaign(client, design_space=space(pool))
    path = f"/v1/campaigns/{campaign['id']}/proposals"
    request = ProposalRequest.model_validate({"count": 1})
    print_ = idempotency.fingerprint("POST", path, request.model_dump_json())
    before, first, plan = _counts(db), [], campaigns._plan

    def overtaken_plan(*args):
        if not first:  # the late request's first plan: the copy runs and commits now
            first.append(None)  # the copy's own plans go straight through
            headers = ADMIN | {"Idempotency-Key": "racing"}
            copy = client.post(path, headers=headers, json=request.model_dump())
            assert copy.status_code == 201, copy.text
            first[0] = copy.json()
        return plan(*args)

    monkeypatch.setattr(campaigns, "_plan", overtaken_plan)

    def late(claim):
        return campaigns.propose(
            db, campaign["id"], request, proposed_by="admin", project_id=None, claim=claim
        )

    status, body = idempotency.run(db, ENV_ADMIN_ID, "racing", print_, late, 201)
    assert (status, body) == (201, first[0])
    assert _counts(db) == (before[0] + 1, before[1])
    with db.read() as session:
        assert session.get(IdempotencyRecord, (ENV_ADMIN_ID, "racing")).response_body == first[0]


def test_bad_inputs_are_problems_and_write_nothing(client, db):
    campaign = make_campaign(client)
    batch = propose(client, campaign["id"], 2)
    url = f"/v1/campaigns/{campaign['id']}/observations"
    good = {"experiment_id": batch[0]["id"], "value": 1.0}
    bad_items = {
        "observations[1].value": {"experiment_id": batch[1]["id"], "value": "NaN"},
        "observations[1].parameters.temperature": {
            "parameters": {"temperature": 999.0, "cycles": 1, "solvent": "water"},
            "value": 1.0,
        },
        "observations[1].parameters": {
            "parameters": {"temp": 300.0, "cycles": 1, "solvent": "water"},
            "value": 1.0,
        },
        "observations[1].experiment_id": {"experiment_id": "no-such-id", "value": 1.0},
    }
    before = _counts(db)
    with db.read() as session:
        snapshot = session.get(BeliefSnapshot, campaign["id"]).belief
    for field, item in bad_items.items():
        first = f'{{"experiment_id": "{good["experiment_id"]}", "value": 1.0}}'
        second = str(item).replace("'", '"').replace('"NaN"', "NaN")  # JSON's NaN token
        raw = f'{{"observations": [{first}, {second}]}}'
        response = client.post(
            url, headers=ADMIN | {"content-type": "application/json"}, content=raw
        )
        assert 400 <= response.status_code < 500, response.text
        problem = response.json()
        assert problem["field"] == field and problem["status"] == response.status_code
        assert {"type", "title", "detail"} <= set(problem)
    assert _counts(db) == before
    with db.read() as session:
        assert session.get(BeliefSnapshot, campaign["id"]).belief == snapshot
    assert client.get(f"/v1/campaigns/{campaign['id']}", headers=ADMIN).json()["version"] == 1


def test_oversized_body_is_413_even_when_streamed_without_length(client, db):
    campaign = make_campaign(client)

    def chunks():
        yield b'{"observations": ['
        for _ in range(9 * 1024):
            yield b'{"parameters": {"temperature": 300}, "value": 1.0},' * 20
        yield b"]}"

    response = client.post(
        f"/v1/campaigns/{campaign['id']}/observations",
        headers=ADMIN | {"content-type": "application/json"},
        content=chunks(),
    )
    assert response.status_code == 413
    assert response.headers["content-type"].startswith("application/problem+json")
    assert _counts(db) == (0, 0)


def test_a_pool_of_10000_candidates_fits_in_a_request(client):
    campaign = make_campaign(client, design_space=space(pool=10_000))
    [experiment] = propose(client, campaign["id"], 1)
    assert experiment["candidate_index"] is not None


def test_pool_never_reproposes_and_says_when_exhausted(client):
    pool = space(pool=6)
    campaign = make_campaign(client, design_space=pool)
    first = propose(client, campaign["id"], 3)
    measured = {"observations": [{"experiment_id": first[0]["id"], "value": 1.0}]}
    client.post(f"/v1/campaigns/{campaign['id']}/observations", headers=ADMIN, json=measured)
    rest = propose(client, campaign["id"], 3)
    indices = [e["candidate_index"] for e in first + rest]
    assert sorted(indices) == list(range(6))
    for e in first + rest:
        assert e["parameters"] == pool["candidates"][e["candidate_index"]]
    response = client.post(
        f"/v1/campaigns/{campaign['id']}/proposals", headers=ADMIN, json={"count": 1}
    )
    assert response.status_code == 409 and response.json()["available"] == 0


def test_seeded_campaigns_propose_the_same_experiments(client):
    a, b = make_campaign(client, seed=11), make_campaign(client, seed=11)
    c = make_campaign(client, seed=12)
    pa, pb, pc = (propose(client, x["id"], 3) for x in (a, b, c))
    assert [e["parameters"] for e in pa] == [e["parameters"] for e in pb]
    assert [e["parameters"] for e in pa] != [e["parameters"] for e in pc]


def test_lists_paginate_with_opaque_cursors(client):
    campaign = make_campaign(client)
    made = propose(client, campaign["id"], 7)
    seen, cursor = [], None
    while True:
        params = {"limit": 3} | ({"cursor": cursor} if cursor else {})
        page = client.get(
            f"/v1/campaigns/{campaign['id']}/experiments", headers=ADMIN, params=params
        ).json()
        seen += [e["id"] for e in page["experiments"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == [e["id"] for e in made]
    for name in ("a", "b", "c"):
        make_campaign(client, name=name)
    first = client.get("/v1/campaigns", headers=ADMIN, params={"limit": 2}).json()
    second = client.get(
        "/v1/campaigns", headers=ADMIN, params={"limit": 2, "cursor": first["next_cursor"]}
    ).json()
    assert second["next_cursor"] is None
    assert len({c["id"] for c in first["campaigns"] + second["campaigns"]}) == 4
    bad = client.get("/v1/campaigns", headers=ADMIN, params={"cursor": "garbage"})
    assert bad.status_code == 422 and bad.json()["field"] == "cursor"
    assert client.get("/v1/campaigns", headers=ADMIN, params={"limit": 10_001}).status_code == 422


def test_a_key_never_sees_another_projects_campaigns(client):
    lab_a = make_key(client, "lab-a", ["read", "propose", "observe"])
    lab_b = make_key(client, "lab-b", ["read", "propose", "observe"])
    campaign = make_campaign(client, headers=lab_a)
    assert campaign["project"] == "lab-a"
    cid = campaign["id"]
    [experiment] = propose(client, cid, 1, headers=lab_a)
    for method, path, body in [
        ("GET", f"/v1/campaigns/{cid}", None),
        ("GET", f"/v1/campaigns/{cid}/experiments", None),
        ("GET", f"/v1/campaigns/{cid}/belief", None),
        ("POST", f"/v1/campaigns/{cid}/proposals", {"count": 1}),
        (
            "POST",
            f"/v1/campaigns/{cid}/observations",
            {"observations": [{"experiment_id": experiment["id"], "value": 1.0}]},
        ),
        ("DELETE", f"/v1/campaigns/{cid}", None),
    ]:
        response = client.request(method, path, headers=lab_b, json=body)
        assert response.status_code == 404, (method, path, response.text)
    assert client.get("/v1/campaigns", headers=lab_b).json()["campaigns"] == []
    assert len(client.get("/v1/campaigns", headers=ADMIN).json()["campaigns"]) == 1
    other = client.post("/v1/campaigns", headers=lab_b, json=campaign_body(project="lab-a"))
    assert other.status_code == 403


def test_scopes_are_enforced_per_route(client):
    reader = make_key(client, "lab", ["read"])
    robot = make_key(client, "lab", ["observe"])
    campaign = make_campaign(client, project="lab")
    assert client.get(f"/v1/campaigns/{campaign['id']}", headers=reader).status_code == 200
    assert (
        client.post(
            f"/v1/campaigns/{campaign['id']}/proposals", headers=reader, json={"count": 1}
        ).status_code
        == 403
    )
    assert client.get(f"/v1/campaigns/{campaign['id']}", headers=robot).status_code == 403
    [experiment] = propose(client, campaign["id"], 1)
    ok = client.post(
        f"/v1/campaigns/{campaign['id']}/observations",
        headers=robot,
        json={"observations": [{"experiment_id": experiment["id"], "value": 1}]},
    )
    assert ok.status_code == 200
    assert (
        client.post(
            "/v1/api-keys", headers=reader, json={"name": "x", "scopes": ["admin"]}
        ).status_code
        == 403
    )


def test_failed_authentications_are_rate_limited(client):
    statuses = [
        client.get("/v1/agents", headers={"Authorization": "Bearer wrong"}).status_code
        for _ in range(7)
    ]
    assert statuses[:5] == [401] * 5 and statuses[-1] == 429
    assert client.get("/v1/agents", headers=ADMIN).status_code == 429


def test_async_proposal_job_completes(client):
    campaign = make_campaign(client)
    response = client.post(
        f"/v1/campaigns/{campaign['id']}/proposals", headers=ADMIN, json={"count": 2, "async": True}
    )
    assert response.status_code == 202 and response.json()["status"] == "queued"
    job_id = response.json()["id"]
    assert response.headers["location"] == f"/v1/jobs/{job_id}"
    for _ in range(200):
        job = client.get(f"/v1/jobs/{job_id}", headers=ADMIN).json()
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.05)
    assert job["status"] == "succeeded" and job["attempts"] == 1
    assert len(job["result"]["experiments"]) == 2
    listed = client.get(
        f"/v1/campaigns/{campaign['id']}/experiments", headers=ADMIN, params={"status": "pending"}
    ).json()["experiments"]
    assert {e["id"] for e in listed} == {e["id"] for e in job["result"]["experiments"]}
    assert client.post(f"/v1/jobs/{job_id}/cancel", headers=ADMIN).status_code == 409


def test_cancel_and_archive(client):
    campaign = make_campaign(client)
    [experiment] = propose(client, campaign["id"], 1)
    url = f"/v1/campaigns/{campaign['id']}/experiments/{experiment['id']}/cancel"
    assert client.post(url, headers=ADMIN).json()["status"] == "cancelled"
    assert client.post(url, headers=ADMIN).status_code == 409
    archived = client.delete(f"/v1/campaigns/{campaign['id']}", headers=ADMIN).json()
    assert archived["archived"] is True
    assert (
        client.post(
            f"/v1/campaigns/{campaign['id']}/proposals", headers=ADMIN, json={"count": 1}
        ).status_code
        == 409
    )
    assert client.get("/v1/campaigns", headers=ADMIN).json()["campaigns"] == []


def test_refused_cancels_name_the_reason_and_change_nothing(client):
    campaign, other = make_campaign(client), make_campaign(client)
    [pending, done] = propose(client, campaign["id"], 2)
    [elsewhere] = propose(client, other["id"], 1)
    base = f"/v1/campaigns/{campaign['id']}"
    observed = {"observations": [{"experiment_id": done["id"], "value": 1.0}]}
    assert client.post(f"{base}/observations", headers=ADMIN, json=observed).status_code == 200
    outsider = make_key(client, "another-lab", ["read", "propose", "observe"])

    def refusal(experiment_id: str, headers=ADMIN) -> tuple[int, str]:
        version = client.get(base, headers=ADMIN).json()["version"]
        response = client.post(f"{base}/experiments/{experiment_id}/cancel", headers=headers)
        assert client.get(base, headers=ADMIN).json()["version"] == version  # rolled back
        return response.status_code, response.json()["type"].rsplit(":", 1)[-1]

    assert refusal("no-such-experiment") == (404, "experiment-not-found")
    assert refusal(elsewhere["id"]) == (404, "experiment-not-found")
    assert refusal(done["id"]) == (409, "not-pending")
    assert refusal(pending["id"], outsider) == (404, "campaign-not-found")
    assert client.delete(base, headers=ADMIN).status_code == 200
    assert refusal(pending["id"]) == (409, "campaign-archived")
    listed = client.get(f"{base}/experiments", headers=ADMIN, params={"status": "pending"})
    assert [e["id"] for e in listed.json()["experiments"]] == [pending["id"]]


def test_campaign_validation_names_the_field(client):
    bad_space = campaign_body(
        design_space={"parameters": [{"name": "x", "type": "continuous", "low": 1.0, "high": 0.0}]}
    )
    response = client.post("/v1/campaigns", headers=ADMIN, json=bad_space)
    assert response.status_code == 422
    assert response.json()["field"] == "design_space.parameters[0].high"
    response = client.post("/v1/campaigns", headers=ADMIN, json=campaign_body(agent="nope"))
    assert response.status_code == 422 and response.json()["field"] == "agent"
    response = client.post("/v1/campaigns", headers=ADMIN, json=campaign_body(budgett=3))
    assert response.status_code == 422 and response.json()["field"] == "budgett"


def test_health_readiness_and_agents(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}
    agents = client.get("/v1/agents", headers=ADMIN).json()["agents"]
    assert "random" in {a["id"] for a in agents}
    assert client.get("/docs").status_code == 200


def test_a_retried_proposal_returns_the_same_experiments(client, db):
    campaign = make_campaign(client)
    url = f"/v1/campaigns/{campaign['id']}/proposals"
    headers = ADMIN | {"Idempotency-Key": "plan-1"}
    first = client.post(url, headers=headers, json={"count": 2})
    repeat = client.post(url, headers=headers, json={"count": 2})
    assert first.status_code == repeat.status_code == 201
    assert repeat.json() == first.json()
    assert _counts(db) == (2, 0)


def test_cors_is_off_by_default(client):
    response = client.options(
        "/v1/agents",
        headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "GET"},
    )
    assert "access-control-allow-origin" not in response.headers


def test_belief_at_must_be_a_list_of_valid_points(client):
    campaign = make_campaign(client)
    url = f"/v1/campaigns/{campaign['id']}/belief"
    assert client.get(url, headers=ADMIN, params={"at": "{oops"}).json()["field"] == "at"
    outside = '[{"temperature": 1000, "cycles": 1, "solvent": "water"}]'
    response = client.get(url, headers=ADMIN, params={"at": outside})
    assert response.status_code == 422 and response.json()["field"] == "at[0].temperature"


def test_admin_key_is_generated_once_printed_and_stored_hashed(database_url, tmp_path, capsys):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.models import ApiKey
    from service.settings import Settings

    settings = Settings(database_url=database_url, data_dir=tmp_path, job_backend="inprocess")
    with TestClient(create_app(settings)) as first:
        printed = capsys.readouterr().out
        key = printed.rsplit(" ", 1)[-1].strip()
        assert key.startswith("basil_")
        assert (
            first.get("/v1/agents", headers={"Authorization": f"Bearer {key}"}).status_code == 200
        )
        with first.app.state.runtime.db.read() as session:
            hashes = [row.secret_hash for row in session.scalars(select(ApiKey))]
        assert len(hashes) == 1 and key.split("_", 2)[2] not in hashes[0]
    with TestClient(create_app(settings)) as second:
        assert "admin key" not in capsys.readouterr().out
        assert (
            second.get("/v1/agents", headers={"Authorization": f"Bearer {key}"}).status_code == 200
        )
