"""Bad input answers 4xx problem+json naming what to fix, and writes nothing."""

from __future__ import annotations

import json
import uuid

import httpx
import pytest

from service.client import BasilError

pytestmark = pytest.mark.integration

MiB = 1024 * 1024


def _state(client, campaign_id: str) -> tuple:
    """Everything a bad request must leave untouched."""
    campaign = client.get_campaign(campaign_id)
    return (campaign["version"], client.list_experiments(campaign_id)["experiments"],
            client.history(campaign_id)["observations"])


def _assert_problem(response: httpx.Response, status: int, mentions: str | None = None) -> None:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    problem = response.json()
    assert problem["status"] == status and problem["title"]
    if mentions is not None:  # the field to fix is named
        assert mentions in f"{problem.get('field')} {problem['detail']}", problem


def test_bad_observations_are_rejected_and_write_nothing(server, client, project_key,
                                                         new_campaign):
    campaign = new_campaign()
    pending = client.propose(campaign["id"], 2)["experiments"]
    good = {"experiment_id": pending[0]["id"], "value": 1.25}
    before = _state(client, campaign["id"])
    url = f"{server.base_url}/v1/campaigns/{campaign['id']}/observations"
    headers = {"Authorization": f"Bearer {project_key}", "Content-Type": "application/json"}

    def post(raw: str) -> httpx.Response:
        return httpx.post(url, content=raw, headers=headers, timeout=30)

    def body(*observations) -> str:
        return json.dumps({"observations": list(observations)})

    in_box = {"temperature": 50.0, "ratio": 0.5}
    bad_requests = {
        # Python's json writes the NaN/Infinity tokens that many parsers accept: they must not.
        "nan value": (body(good, {**good, "experiment_id": pending[1]["id"],
                                  "value": float("nan")}), "value"),
        "infinite value": (body({"parameters": in_box, "value": float("inf")}), "value"),
        "string value": (body({**good, "value": "high"}), "value"),
        "wrong name": (body({"parameters": {"temperature": 50.0, "ratiO": 0.5}, "value": 1.0}),
                       "ratiO"),
        "missing name": (body({"parameters": {"temperature": 50.0}, "value": 1.0}), "ratio"),
        "out of range": (body({"parameters": {**in_box, "temperature": 81.0}, "value": 1.0}),
                         "temperature"),
        "below a log-scale low": (body({"parameters": {**in_box, "ratio": 0.0}, "value": 1.0}),
                                  "ratio"),
        "unknown experiment": (body(good, {"experiment_id": str(uuid.uuid4()), "value": 1.0}),
                               None),
        "neither id nor parameters": (body({"value": 1.0}), None),
        "not json": ("{observations: [", None),
    }
    for name, (raw, mentions) in bad_requests.items():
        response = post(raw)
        assert 400 <= response.status_code < 500, (name, response.status_code, response.text)
        _assert_problem(response, response.status_code, mentions)
        assert _state(client, campaign["id"]) == before, name

    too_big = json.dumps({"observations": [good], "padding": "x" * (8 * MiB + 1)})
    _assert_problem(post(too_big), 413)
    assert _state(client, campaign["id"]) == before

    # The good observation alone is accepted; completing it again is a conflict that shows
    # the result already stored, and changes nothing.
    client.observe(campaign["id"], [good])
    after = _state(client, campaign["id"])
    with pytest.raises(BasilError) as conflict:
        client.observe(campaign["id"], [{**good, "value": 2.0}])
    assert conflict.value.status == 409
    assert "1.25" in json.dumps(conflict.value.problem)
    assert _state(client, campaign["id"]) == after


def test_a_large_pool_fits_the_body_limit(client, box):
    """10,000 candidates (well under 8 MiB) are accepted; a pool campaign proposes from them
    and echoes the candidate's values exactly."""
    candidates = [{"temperature": 20.0 + i * 0.006, "ratio": 0.01 + (i % 97) / 100}
                  for i in range(10_000)]
    campaign = client.create_campaign(
        name="pool", agent="random", budget=10, seed=1,
        design_space={**box, "candidates": candidates},
        objective={"name": "yield", "goal": "maximize"})
    experiments = client.propose(campaign["id"], 4)["experiments"]
    assert len({e["candidate_index"] for e in experiments}) == 4
    for experiment in experiments:
        assert experiment["parameters"] == candidates[experiment["candidate_index"]]


def test_bad_campaigns_name_the_offending_field(server, client, project_key, box):
    url = f"{server.base_url}/v1/campaigns"
    headers = {"Authorization": f"Bearer {project_key}"}
    base = {"name": "bad", "agent": "random", "design_space": box,
            "objective": {"name": "yield", "goal": "maximize"}, "budget": 10}
    swapped = {"parameters": [{"name": "t", "type": "continuous", "low": 5.0, "high": 1.0}]}
    cases = {
        "high": {**base, "design_space": swapped},
        "agent": {**base, "agent": "no-such-agent"},
        "goal": {**base, "objective": {"name": "yield", "goal": "sideways"}},
        "type": {**base, "design_space": {"parameters": [{"name": "t", "type": "complex"}]}},
    }
    for field, body in cases.items():
        response = httpx.post(url, json=body, headers=headers, timeout=30)
        assert 400 <= response.status_code < 500, (field, response.text)
        _assert_problem(response, response.status_code, field)
    assert client.list_campaigns()["campaigns"] == []
