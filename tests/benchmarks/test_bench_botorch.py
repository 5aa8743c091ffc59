"""The optional BoTorch agents (the ``bench`` extra); skipped when torch/botorch are absent."""

import jax
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("botorch")

from agents.base import PlanningBudget  # noqa: E402
from benchmarks import botorch_agents, harness  # noqa: E402


def test_botorch_agents_are_offered_by_the_harness_only():
    from agents import registry

    assert {"botorch-logei", "botorch-ucb"} <= set(harness.available_agents())
    assert not {"botorch-logei", "botorch-ucb"} & set(registry.agent_ids())


def test_botorch_campaigns_run_on_the_same_tasks_as_the_others():
    report = harness.run_benchmark(
        ["random", "botorch-logei", "botorch-ucb"], "fourier", dims=1, steps=4, tasks=2, seed=1
    )
    rows = {row["agent"]: row for row in report["results"]}
    assert rows.keys() == {"random", "botorch-logei", "botorch-ucb"}
    for row in rows.values():
        assert min(row["per_task"]["cumulative_regret"]) >= 0.0
    # both start from the same 2 Sobol points of each campaign
    first = [rows[a]["simple_regret_curve"][1]["median"] for a in ("botorch-logei", "botorch-ucb")]
    assert first[0] == first[1]


@pytest.mark.parametrize("agent_type", [botorch_agents.BoTorchLogEI, botorch_agents.BoTorchUCB])
def test_batches_with_pending_are_distinct_points_in_the_box(agent_type):
    space = harness._box_space(["a", "b"])
    agent = agent_type()
    belief = agent.init_belief(space, 0)
    rng = np.random.default_rng(0)
    for x in rng.uniform(size=(5, 2)):
        belief = agent.update(space, belief, x, float(-np.sum((x - 0.3) ** 2)))
    pending = np.array([[0.3, 0.3]])
    points = agent.propose(space, belief, pending, 3, PlanningBudget(), jax.random.key(0)).points
    assert points.shape == (3, 2) and np.all((points >= 0) & (points <= 1))
    gaps = np.linalg.norm(
        np.vstack([points, pending])[:, None] - np.vstack([points, pending]), axis=-1
    )
    assert np.all(gaps[np.triu_indices(4, 1)] > 1e-4)


def test_pool_campaigns_never_repropose_a_measured_candidate():
    # the harness raises if a proposal repeats a measured candidate
    report = harness.run_benchmark(["botorch-logei"], "pool", dims=2, steps=6, tasks=1, seed=0)
    assert report["results"][0]["experiments_to_quantile"]["median"] >= 1
