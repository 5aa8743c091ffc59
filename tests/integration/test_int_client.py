"""The client against a real server: pagination, archive, the async client, run_campaign."""

from __future__ import annotations

import asyncio

import pytest

from service.client import AsyncBasilClient, BasilError

pytestmark = pytest.mark.integration


def test_iterators_walk_every_page(client, new_campaign):
    made = [new_campaign(name=f"c{i}")["id"] for i in range(5)]
    page = client.list_campaigns(limit=2)
    assert len(page["campaigns"]) == 2 and page["next_cursor"] is not None
    assert [c["id"] for c in client.iter_campaigns(page_size=2)] == [
        c["id"] for c in client.list_campaigns()["campaigns"]]
    assert sorted(c["id"] for c in client.iter_campaigns(page_size=2)) == sorted(made)

    cid = made[0]
    proposed = [e["id"] for e in client.propose(cid, 5)["experiments"]]
    assert [e["id"] for e in client.iter_experiments(cid, page_size=2)] == proposed
    client.observe(cid, [{"experiment_id": e, "value": float(i)} for i, e in enumerate(proposed)])
    assert [o["experiment_id"] for o in client.iter_history(cid, page_size=3)] == proposed

    client.archive_campaign(cid)
    assert client.get_campaign(cid)["archived"] is True
    with pytest.raises(BasilError) as error:
        client.propose(cid)
    assert 400 <= error.value.status < 500


def test_run_campaign_spends_the_budget(client, new_campaign):
    cid = new_campaign(budget=9)["id"]
    outcomes = iter([0.1, None, 0.4, 0.2, None, 0.9, 0.3, 0.5, 0.6])
    runs = client.run_campaign(cid, lambda parameters: next(outcomes), batch_size=4, budget=9)
    assert len(runs) == 9
    counts = client.get_campaign(cid)["counts"]
    assert (counts["completed"], counts["failed"], counts["pending"]) == (7, 2, 0)
    assert client.get_campaign(cid)["best"]["value"] == 0.9


def test_async_client_posts_concurrently(server, project_key, new_campaign):
    cid = new_campaign(budget=16)["id"]

    async def drive() -> tuple[list, dict, list]:
        async with AsyncBasilClient(server.base_url, project_key) as client:
            experiments = (await client.propose(cid, 8))["experiments"]
            await asyncio.gather(*(client.tell(cid, e["id"], float(i))
                                   for i, e in enumerate(experiments)))
            history = [o async for o in client.iter_history(cid, page_size=3)]
            return experiments, await client.belief(cid), history

    experiments, belief, history = asyncio.run(drive())
    assert belief["step"] == 8
    assert sorted((o["experiment_id"], o["value"]) for o in history) == sorted(
        (e["id"], float(i)) for i, e in enumerate(experiments))
