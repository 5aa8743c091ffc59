"""API keys: a key sees only its project; scopes limit what it may do; keys are required."""

from __future__ import annotations

import httpx
import pytest

from service.client import BasilClient, BasilError

pytestmark = pytest.mark.integration


def _status(call) -> int:
    with pytest.raises(BasilError) as error:
        call()
    return error.value.status


def test_a_key_never_sees_another_projects_campaigns(server, admin, project, new_campaign):
    scopes = ["read", "propose", "observe"]
    key_a = admin.create_api_key("robot a", f"{project}-a", scopes)["key"]
    key_b = admin.create_api_key("robot b", f"{project}-b", scopes)["key"]
    with BasilClient(server.base_url, key_a) as a, BasilClient(server.base_url, key_b) as b:
        mine = new_campaign(client=a)
        assert a.get_campaign(mine["id"])["id"] == mine["id"]
        experiment = a.propose(mine["id"])["experiments"][0]
        before = (a.get_campaign(mine["id"]), a.history(mine["id"]))

        cid, eid = mine["id"], experiment["id"]
        attempts = {
            "get": lambda: b.get_campaign(cid),
            "propose": lambda: b.propose(cid),
            "observe": lambda: b.tell(cid, eid, 1.0),
            "experiments": lambda: b.list_experiments(cid),
            "cancel": lambda: b.cancel_experiment(cid, eid),
            "belief": lambda: b.belief(cid),
            "history": lambda: b.history(cid),
            "archive": lambda: b.archive_campaign(cid),
        }
        for name, attempt in attempts.items():
            assert _status(attempt) == 404, name
        assert [c["id"] for c in b.list_campaigns()["campaigns"]] == []
        assert (a.get_campaign(cid), a.history(cid)) == before

    # The admin key sees every project's campaigns.
    assert cid in {c["id"] for c in admin.iter_campaigns()}


def test_keys_and_scopes_are_enforced(server, admin, project, new_campaign):
    campaign = new_campaign()
    url = f"{server.base_url}/v1/campaigns/{campaign['id']}"
    assert httpx.get(url, timeout=10).status_code == 401
    wrong = httpx.get(url, headers={"Authorization": "Bearer not-a-key"}, timeout=10)
    assert wrong.status_code == 401
    assert wrong.headers["content-type"].startswith("application/problem+json")

    reader_key = admin.create_api_key("viewer", project, ["read"])["key"]
    with BasilClient(server.base_url, reader_key) as reader:
        assert reader.get_campaign(campaign["id"])["id"] == campaign["id"]
        assert _status(lambda: reader.propose(campaign["id"])) == 403
        assert _status(lambda: reader.create_api_key("x", project, ["admin"])) == 403
    assert admin.list_experiments(campaign["id"])["experiments"] == []
