"""Property: a valid observation batch repeated any number of times with one
``Idempotency-Key`` is written once, and every repeat gets the first answer back."""

from __future__ import annotations

import uuid

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.service.conftest import ADMIN, make_campaign, propose

values = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
outcomes = st.one_of(values.map(lambda v: {"value": v}), st.just({"failed": True}))
unsolicited = st.fixed_dictionaries(
    {
        "parameters": st.fixed_dictionaries(
            {
                "temperature": st.floats(280.0, 400.0),
                "cycles": st.integers(1, 10),
                "solvent": st.sampled_from(["water", "ethanol", "dmso"]),
            }
        ),
        "value": values,
    }
)


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    outcomes=st.lists(outcomes, min_size=0, max_size=4),
    extra=st.lists(unsolicited, max_size=2),
    repeats=st.integers(1, 5),
    data=st.data(),
)
def test_prod_repeated_batch_is_written_once(client, outcomes, extra, repeats, data):
    if not outcomes and not extra:
        extra = [
            {"parameters": {"temperature": 300.0, "cycles": 2, "solvent": "water"}, "value": 1.0}
        ]
    cid = make_campaign(client)["id"]
    experiments = propose(client, cid, len(outcomes) + 1) if outcomes else []
    batch = [{"experiment_id": e["id"], **o} for e, o in zip(experiments, outcomes, strict=False)]
    batch = data.draw(st.permutations(batch + extra))
    headers = {**ADMIN, "Idempotency-Key": uuid.uuid4().hex}
    url = f"/v1/campaigns/{cid}/observations"
    answers = [
        client.post(url, headers=headers, json={"observations": batch}) for _ in range(repeats)
    ]
    assert answers[0].status_code == 200, answers[0].text
    assert all(a.status_code == 200 and a.json() == answers[0].json() for a in answers)
    history = client.get(f"/v1/campaigns/{cid}/history", headers=ADMIN).json()["observations"]
    assert len(history) == len(batch)
    campaign = client.get(f"/v1/campaigns/{cid}", headers=ADMIN).json()
    assert campaign["version"] == answers[0].json()["version"]  # no write after the first
    failed = sum(1 for o in batch if o.get("failed"))
    assert campaign["counts"]["failed"] == failed
    assert campaign["counts"]["completed"] == len(batch) - failed
    assert campaign["counts"]["pending"] == len(experiments) - len(outcomes)
