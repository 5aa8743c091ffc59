"""GP agents end to end: pools, mixed spaces, batches, determinism, summaries, a 1-D toy."""

import jax
import numpy as np
import pytest

from agents.base import PlanningBudget, ProposalRequest, dumps_belief, loads_belief
from agents.baselines.gp_agents import GPExpectedImprovement, GPThompson, GPUpperConfidenceBound
from agents.baselines.random import RandomAgent
from agents.space import DesignSpace

AGENTS = [GPExpectedImprovement, GPUpperConfidenceBound, GPThompson]


def _box(dim: int) -> DesignSpace:
    return DesignSpace.build([{"name": f"x{i}", "low": 0.0, "high": 1.0} for i in range(dim)])


def _objective(x: np.ndarray) -> float:
    return float(np.sum(np.sin(5.0 * x) * np.cos(3.0 * x[::-1])))


def _observed(agent, space: DesignSpace, points: np.ndarray, seed: int = 0):
    belief = agent.init_belief(space, seed)
    for x in points:
        belief = agent.update(space, belief, x, _objective(x))
    return belief


def _propose(agent, space, belief, count, key=0, pending=None, excluded=None):
    pending = np.zeros((0, space.frame_dim)) if pending is None else pending
    return agent.propose(
        space, belief, pending, count, PlanningBudget(), jax.random.key(key), excluded
    )


@pytest.mark.parametrize("policy", [*AGENTS, RandomAgent])
def test_pool_proposals_skip_excluded_members_and_are_distinct(policy):
    agent = policy()
    rng = np.random.default_rng(0)
    candidates = [{"x0": float(a), "x1": float(b)} for a, b in rng.uniform(size=(40, 2))]
    space = DesignSpace.build(
        [{"name": "x0", "low": 0, "high": 1}, {"name": "x1", "low": 0, "high": 1}], candidates
    )
    measured = [3, 8, 15, 21, 30]
    excluded = np.zeros(40, bool)
    excluded[measured + [1, 2]] = True  # measured and pending
    belief = _observed(agent, space, space.pool[measured])
    for belief_now in (agent.init_belief(space, 0), belief):
        proposal = _propose(
            agent, space, belief_now, 5, pending=space.pool[[1, 2]], excluded=excluded
        )
        index = proposal.candidate_index
        assert len(set(index.tolist())) == 5
        assert not excluded[index].any()
        np.testing.assert_array_equal(proposal.points, space.pool[index])
    with pytest.raises(ValueError, match="only 33 unused candidates left, 34 requested"):
        _propose(agent, space, belief, 34, excluded=excluded)


@pytest.mark.parametrize("policy", AGENTS)
def test_integer_and_categorical_proposals_are_valid_points(policy):
    agent = policy()
    space = DesignSpace.build(
        [
            {"name": "temperature", "low": 20.0, "high": 80.0},
            {"name": "steps", "type": "integer", "low": 1, "high": 6},
            {"name": "solvent", "type": "categorical", "choices": ["water", "ethanol", "dmso"]},
        ]
    )
    rng = np.random.default_rng(1)
    belief = _observed(agent, space, space.project(rng.uniform(size=(4, space.frame_dim))))
    points = _propose(agent, space, belief, 3).points
    np.testing.assert_allclose(points, space.project(points))
    assert len({tuple(p) for p in np.round(points, 6)}) == 3
    for p in points:
        space.encode(space.decode(p))  # decodes to valid parameter values


@pytest.mark.parametrize("policy", AGENTS)
def test_kriging_believer_batches_of_four_are_distinct(policy):
    agent = policy()
    space = _box(2)
    belief = _observed(agent, space, np.random.default_rng(2).uniform(size=(6, 2)))
    points = _propose(agent, space, belief, 4, pending=np.array([[0.5, 0.5]])).points
    assert points.shape == (4, 2) and np.all((points >= 0) & (points <= 1))
    gaps = np.linalg.norm(points[:, None] - np.vstack([points, [[0.5, 0.5]]])[None], axis=-1)
    gaps[np.arange(4), np.arange(4)] = np.inf
    assert gaps.min() > 1e-3


@pytest.mark.parametrize("policy", AGENTS)
def test_same_key_same_proposal(policy):
    agent = policy()
    space = _box(2)
    belief = _observed(agent, space, np.random.default_rng(3).uniform(size=(5, 2)))
    first = _propose(agent, space, belief, 2, key=4).points
    np.testing.assert_array_equal(first, _propose(agent, space, belief, 2, key=4).points)


def test_first_proposals_fill_the_space():
    agent = GPExpectedImprovement(initial_design=4)
    space = _box(2)
    belief = agent.init_belief(space, 9)
    batch = _propose(agent, space, belief, 4).points
    # one scrambled Sobol sequence: every quadrant gets one of the first four points
    quadrants = {tuple(q) for q in (batch > 0.5).astype(int)}
    assert len(quadrants) == 4
    # a pending point counts as taken: the next request continues the sequence
    continued = _propose(agent, space, belief, 2, pending=batch[:2]).points
    np.testing.assert_allclose(continued, batch[2:])


def test_summary_describes_the_posterior():
    agent = GPExpectedImprovement()
    space = _box(1)
    points = np.array([[0.1], [0.3], [0.5], [0.7], [0.9], [0.2], [0.8]])
    belief = _observed(agent, space, points)
    prior = agent.summarize(space, agent.init_belief(space, 0), points)
    summary = agent.summarize(space, belief, points)
    assert summary.step == 7 and prior.consecutive_kl == 0.0
    np.testing.assert_allclose(summary.mean, [_objective(x) for x in points], atol=0.05)
    far = agent.summarize(space, belief, np.array([[0.0], [1.0]]))
    assert np.all(summary.std < 0.25 * np.std(belief["y"]))
    assert np.all(far.std > summary.std.max())
    assert summary.entropy < prior.entropy
    assert summary.consecutive_kl > 0.0
    # a wild last outcome looks out of distribution
    surprising = agent.update(space, belief, np.array([0.6]), 40.0)
    consistent = agent.update(space, belief, np.array([0.6]), _objective(np.array([0.6])))
    assert (
        agent.summarize(space, surprising, points).ood_score
        > agent.summarize(space, consistent, points).ood_score + 100.0
    )


def _fourier_toy(seed: int):
    """Two harmonics with random amplitudes, phases and shifts (the `fourier` prior, D = 1)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.1, 1.1, size=3)
    phi, c = rng.uniform(0.0, np.pi, size=(2, 2))

    def f(x: np.ndarray) -> float:
        k = np.array([1.0, 2.0])
        return float(a[0] + np.sum(a[1:] * np.cos(2 * np.pi * k * (x[0] - c) - phi)))

    grid = np.linspace(0.0, 1.0, 4001)
    return f, max(f(np.array([g])) for g in grid)


def _simple_regret(agent, seed: int, steps: int = 15) -> float:
    f, best = _fourier_toy(seed)
    space = _box(1)
    belief = agent.init_belief(space, seed)
    found = -np.inf
    for t in range(steps):
        x = _propose(agent, space, belief, 1, key=seed * 100 + t).points[0]
        y = f(x)
        found = max(found, y)
        belief = agent.update(space, belief, x, y)
    return best - found


def test_gp_ei_beats_random_search_on_a_fourier_toy():
    seeds = range(6)
    ei = np.mean([_simple_regret(GPExpectedImprovement(), s) for s in seeds])
    random = np.mean([_simple_regret(RandomAgent(), s) for s in seeds])
    assert ei < 0.5 * random


def test_update_stores_the_fit_and_the_fits_before_it():
    agent = GPExpectedImprovement()
    space = _box(2)
    points = np.random.default_rng(5).uniform(size=(6, 2))
    beliefs = [agent.init_belief(space, 4)]
    for x in points:
        beliefs.append(agent.update(space, beliefs[-1], x, _objective(x)))
    last = beliefs[-1]
    for row in range(4):  # row k of the history is the fit made when n - k points were in
        np.testing.assert_array_equal(
            last["log_lengthscale"][row], beliefs[-1 - row]["log_lengthscale"][0]
        )
    assert not np.array_equal(last["log_lengthscale"][0], beliefs[0]["log_lengthscale"][0])


def test_the_belief_survives_serialisation_and_a_replay_rebuilds_it():
    agent = GPExpectedImprovement()
    space = _box(2)
    points = np.random.default_rng(6).uniform(size=(5, 2))
    stored = agent.init_belief(space, 8)
    for x in points:  # the service: load the snapshot, absorb, store it again
        stored = loads_belief(dumps_belief(agent.update(space, stored, x, _objective(x))))
    replayed = _observed(agent, space, points, seed=8)
    assert set(stored) == set(replayed)
    for name in stored:
        np.testing.assert_array_equal(stored[name], replayed[name])
    np.testing.assert_array_equal(
        _propose(agent, space, stored, 2, key=3).points,
        _propose(agent, space, replayed, 2, key=3).points,
    )


@pytest.mark.parametrize("policy", AGENTS)
def test_propose_many_equals_separate_proposals(policy):
    agent = policy()
    space = _box(2)
    rng = np.random.default_rng(7)
    requests = [  # two shapes of data buffer, so two merged groups, and one initial design
        ProposalRequest(
            space,
            _observed(agent, space, rng.uniform(size=(n, 2)), seed=n),
            np.zeros((0, 2)),
            count,
            PlanningBudget(),
            jax.random.key(n),
        )
        for n, count in [(5, 1), (6, 1), (7, 2), (12, 1), (1, 1)]
    ]
    merged = agent.propose_many(requests)
    for request, proposal in zip(requests, merged, strict=True):
        np.testing.assert_array_equal(proposal.points, agent.propose(*request).points)
