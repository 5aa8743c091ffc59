"""Complete simulated campaigns: the ``lab`` simulator runs the experiments the server
proposes, four at a time; results come back out of order, some fail, some are posted twice."""

from __future__ import annotations

import math
import threading

import jax
import numpy as np
import pytest

from agents.registry import agent_ids
from service.client import BasilError
from simulators import fourier
from simulators.fourier import Fourier
from simulators.lab import Lab

pytestmark = pytest.mark.integration

BATCH = 4
RESULTS = 12  # successful experiments per campaign


def _to_unit(parameters: dict) -> np.ndarray:
    """The lab's [0, 1]^2 point of the campaign's box (see ``box`` in conftest.py)."""
    return np.array([(parameters["temperature"] - 20.0) / 60.0,
                     math.log(parameters["ratio"] / 0.01) / math.log(100.0)])


def test_lab_campaign_in_batches_of_four(admin, new_campaign, agent):
    cid = new_campaign(agent, budget=RESULTS)["id"]
    lab = Lab(Fourier(dims=2), jax.random.key(3), failure_rate=0.25, noise=0.01)
    loop = admin.ask_tell(cid)
    proposed: list[str] = []  # experiment ids in proposal order
    told: list[tuple[str, float | None]] = []  # in arrival order
    now, successes = 0.0, 0
    while successes < RESULTS:
        wanted = min(BATCH - lab.pending, RESULTS - successes - lab.pending)
        if wanted > 0:
            for experiment in loop.ask(wanted):
                assert experiment["status"] == "pending"
                lab.submit(experiment["id"], _to_unit(experiment["parameters"]), now)
                proposed.append(experiment["id"])
        now += 0.25
        for experiment_id, value in lab.poll(now):
            key = f"lab-{experiment_id}"
            answer = loop.tell(experiment_id, value, idempotency_key=key)
            told.append((experiment_id, value))
            successes += value is not None
            if value is not None and len(told) % 3 == 0:
                # The robot lost the answer and retries with its key: the first answer again.
                assert admin.tell(cid, experiment_id, value, idempotency_key=key) == answer
                # A post under a new key is a second result for a completed experiment.
                with pytest.raises(BasilError) as again:
                    admin.tell(cid, experiment_id, value + 1.0)
                assert again.value.status == 409
        assert len(proposed) < 4 * RESULTS, "too many failures: the lab keeps failing"

    arrival = [experiment_id for experiment_id, _ in told]
    assert arrival != proposed[: len(arrival)], "results never came back out of order"
    failures = {experiment_id for experiment_id, value in told if value is None}
    assert failures, "the lab never failed an experiment"

    experiments = {e["id"]: e for e in admin.iter_experiments(cid)}
    assert set(experiments) == set(proposed)
    for experiment_id, value in told:
        if value is None:
            assert experiments[experiment_id]["status"] == "failed"
        else:
            assert experiments[experiment_id]["status"] == "completed"
            assert experiments[experiment_id]["value"] == pytest.approx(value)
    assert list(admin.iter_experiments(cid, status="pending")) == []

    history = list(admin.iter_history(cid))
    assert [(o["experiment_id"], o["value"]) for o in history] == told
    belief = admin.belief(cid)
    assert belief["step"] == RESULTS
    assert history[-1]["belief"]["step"] == belief["step"]
    assert [o["failed"] for o in history] == [value is None for _, value in told]
    assert all(math.isfinite(o["belief"]["entropy"]) for o in history)


def test_async_proposals_through_jobs(admin, new_campaign, model_agent):
    cid = new_campaign(model_agent)["id"]
    first = admin.propose(cid, 2)["experiments"]
    admin.tell(cid, first[0]["id"], 0.5)
    job = admin.submit_proposal_job(cid, 4, particles=32)
    assert job["status"] in ("queued", "running", "succeeded")
    done = admin.wait_job(job["id"], timeout=120)
    batch = done["result"]["experiments"]
    assert len(batch) == 4 and len({e["id"] for e in batch}) == 4
    pending = {e["id"] for e in admin.iter_experiments(cid, status="pending")}
    assert pending == {first[1]["id"]} | {e["id"] for e in batch}
    # The finished job keeps its one result.
    assert admin.get_job(job["id"])["result"] == done["result"]


def test_concurrent_proposals_never_share_a_candidate(admin, box):
    candidates = [{"temperature": 20.0 + i, "ratio": 0.5} for i in range(40)]
    cid = admin.create_campaign(
        name="pool", agent="random", budget=40, seed=2,
        design_space={**box, "candidates": candidates},
        objective={"name": "yield", "goal": "minimize"})["id"]
    handed_out: list[dict] = []
    lock = threading.Lock()

    def request() -> None:
        batch = admin.propose(cid, 2)["experiments"]
        with lock:
            handed_out.extend(batch)

    threads = [threading.Thread(target=request) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    indices = [e["candidate_index"] for e in handed_out]
    assert len(indices) == 16 and len(set(indices)) == 16
    assert len(list(admin.iter_experiments(cid, status="pending"))) == 16


@pytest.mark.skipif("varibased" not in agent_ids(), reason="no shipped varibased checkpoint")
def test_varibased_proposes_the_same_whatever_units_the_lab_reports_in(client, new_campaign):
    """A lab reporting its yield in percent (``100 y + 5``) gets the proposals of a lab
    reporting ``y``, and the predictive back in percent."""
    task = Fourier(dims=2).sample_task(jax.random.key(4))
    units = {"y": lambda y: y, "percent": lambda y: 100.0 * y + 5.0}
    campaigns = {name: new_campaign("varibased", reward="cumulative")["id"] for name in units}
    for _ in range(5):
        proposed = {name: client.propose(cid)["experiments"][0] for name, cid in campaigns.items()}
        parameters = proposed["y"]["parameters"]
        assert proposed["percent"]["parameters"] == pytest.approx(parameters, rel=1e-5)
        y = float(fourier.value(task, jax.numpy.asarray(_to_unit(parameters))))
        for name, cid in campaigns.items():
            client.tell(cid, proposed[name]["id"], units[name](y))
    at = [{"temperature": 50.0, "ratio": 0.1}]
    plain, percent = (client.belief(cid, at=at) for cid in campaigns.values())
    assert percent["entropy"] == pytest.approx(plain["entropy"], rel=1e-4)
    mean, std = (plain["predictions"][0][k] for k in ("mean", "std"))
    assert percent["predictions"][0]["mean"] == pytest.approx(100.0 * mean + 5.0, rel=1e-4)
    assert percent["predictions"][0]["std"] == pytest.approx(100.0 * std, rel=1e-4)
