"""A retried observation post is answered as the first one was and changes nothing."""

from __future__ import annotations

import httpx
import pytest

from service.client import BasilClient, RetryPolicy

pytestmark = pytest.mark.integration


class LoseFirstResponses(httpx.HTTPTransport):
    """Delivers every request to the server but, for the first ``losses`` posts to ``path``,
    drops the answer as a broken connection would: the server has acted, the client
    does not know."""

    def __init__(self, losses: int, path: str = "/observations"):
        super().__init__()
        self.losses = losses
        self.path = path
        self.keys: list[str] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = super().handle_request(request)
        if request.method == "POST" and request.url.path.endswith(self.path):
            self.keys.append(request.headers["Idempotency-Key"])
            if self.losses > 0:
                self.losses -= 1
                response.read()
                raise httpx.ReadError("connection lost", request=request)
        return response


def test_repeated_key_gets_the_first_answer(admin, new_campaign):
    campaign = new_campaign()
    experiment = admin.propose(campaign["id"])["experiments"][0]
    observation = [{"experiment_id": experiment["id"], "value": 0.25}]

    first = admin.observe(campaign["id"], observation, idempotency_key="robot-7-run-1")
    state = (admin.get_campaign(campaign["id"]), admin.history(campaign["id"]))
    again = admin.observe(campaign["id"], observation, idempotency_key="robot-7-run-1")
    assert again == first
    assert (admin.get_campaign(campaign["id"]), admin.history(campaign["id"])) == state
    assert len(state[1]["observations"]) == 1


def test_client_retries_lost_answers_with_the_same_key(server, admin, new_campaign):
    campaign = new_campaign()
    experiments = admin.propose(campaign["id"], 2)["experiments"]
    lossy = LoseFirstResponses(losses=2)
    with BasilClient(server.base_url, server.admin_key, transport=lossy,
                     retry=RetryPolicy(attempts=4, base_delay=0.01)) as client:
        client.tell(campaign["id"], experiments[0]["id"], 1.5)
        client.tell(campaign["id"], experiments[1]["id"], -0.5)

    # Three posts for the first call (two answers lost) under one key, one for the second.
    assert len(lossy.keys) == 4
    assert lossy.keys[0] == lossy.keys[1] == lossy.keys[2] != lossy.keys[3]
    history = admin.history(campaign["id"])["observations"]
    assert [(o["experiment_id"], o["value"]) for o in history] == [
        (experiments[0]["id"], 1.5), (experiments[1]["id"], -0.5)]
    assert admin.list_experiments(campaign["id"], status="pending")["experiments"] == []


def test_lost_proposal_answer_is_retried_without_a_second_batch(server, admin, new_campaign):
    campaign = new_campaign()
    lossy = LoseFirstResponses(losses=1, path="/proposals")
    with BasilClient(server.base_url, server.admin_key, transport=lossy,
                     retry=RetryPolicy(attempts=3, base_delay=0.01)) as client:
        batch = client.propose(campaign["id"], 3)["experiments"]
    assert len(lossy.keys) == 2 and lossy.keys[0] == lossy.keys[1]
    pending = [e["id"] for e in admin.iter_experiments(campaign["id"], status="pending")]
    assert pending == [e["id"] for e in batch]
