"""A restart in the middle of a campaign keeps every experiment and the identical belief."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.integration

QUERY = [{"temperature": 25.0, "ratio": 0.02}, {"temperature": 60.0, "ratio": 0.3}]


def _snapshot(admin, cid: str) -> dict:
    return {
        "campaign": admin.get_campaign(cid),
        "experiments": sorted(admin.iter_experiments(cid), key=lambda e: e["id"]),
        "belief": admin.belief(cid, at=QUERY),
        "history": list(admin.iter_history(cid)),
    }


def test_restart_keeps_experiments_and_belief(server, admin, new_campaign, model_agent):
    """The server is SIGKILLed (the harder case; a graceful stop ends every session)."""
    cid = new_campaign(model_agent)["id"]
    first = admin.propose(cid, 4)["experiments"]
    for experiment, value in zip(first[::-1], (0.3, 1.2, -0.4), strict=False):  # out of order
        admin.tell(cid, experiment["id"], value)
    admin.cancel_experiment(cid, first[0]["id"])
    admin.propose(cid, 2)
    before = _snapshot(admin, cid)
    assert before["belief"]["step"] == 3 and len(before["belief"]["predictions"]) == len(QUERY)

    server.restart(kill=True)

    assert _snapshot(admin, cid) == before
    # The campaign carries on where it stopped.
    more = admin.propose(cid, 2)["experiments"]
    assert not {e["id"] for e in more} & {e["id"] for e in before["experiments"]}
    admin.tell(cid, more[0]["id"], 0.9)
    assert admin.belief(cid)["step"] == 4
