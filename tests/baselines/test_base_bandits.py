"""Bandit policies: validity of spaces and outcomes, batching, preference for the better arm."""

import jax
import numpy as np
import pytest

from agents.base import PlanningBudget
from agents.baselines.bandits import BayesUCBBandit, ThompsonBandit, UCB1Bandit
from agents.baselines.bayes_optimal import BayesOptimalBanditAgent
from agents.space import DesignSpace

POLICIES = [ThompsonBandit, BayesUCBBandit, UCB1Bandit, BayesOptimalBanditAgent]
ARMS = 3


def _space(arms: int = ARMS) -> DesignSpace:
    return DesignSpace.build([{"name": "arm", "type": "categorical", "choices": list(range(arms))}])


def _propose(agent, space, belief, key, count=1, pending=None):
    pending = np.zeros((0, space.frame_dim)) if pending is None else pending
    return agent.propose(space, belief, pending, count, PlanningBudget(), key).points


def _run(agent, means: np.ndarray, steps: int, seed: int) -> np.ndarray:
    """Arms pulled in one simulated campaign."""
    space = _space(len(means))
    belief = agent.init_belief(space, seed)
    rng = np.random.default_rng(seed)
    pulls = []
    for t in range(steps):
        x = _propose(agent, space, belief, jax.random.key(seed * 1000 + t))[0]
        arm = int(np.argmax(x))
        belief = agent.update(space, belief, x, float(rng.uniform() < means[arm]))
        pulls.append(arm)
    return np.array(pulls)


@pytest.mark.parametrize("policy", POLICIES)
def test_pulls_the_better_arm_after_enough_data(policy):
    agent = policy(horizon=30) if policy is BayesOptimalBanditAgent else policy()
    means = np.array([0.2, 0.45, 0.8])
    late = np.concatenate([_run(agent, means, 40, seed)[-15:] for seed in range(8)])
    assert np.mean(late == 2) > 0.7


@pytest.mark.parametrize("policy", POLICIES)
def test_a_clear_record_decides_the_pull(policy):
    agent = policy()
    space = _space()
    belief = agent.init_belief(space, 0)
    belief["successes"] = np.array([3.0, 4.0, 16.0])
    belief["failures"] = np.array([17.0, 16.0, 4.0])
    picks = [np.argmax(_propose(agent, space, belief, jax.random.key(k))[0]) for k in range(20)]
    assert picks.count(2) >= 19


@pytest.mark.parametrize("policy", POLICIES)
def test_same_key_same_proposal(policy):
    agent = policy()
    space = _space()
    belief = agent.update(space, agent.init_belief(space, 0), np.eye(ARMS)[1], 1.0)
    first = _propose(agent, space, belief, jax.random.key(7), count=2)
    np.testing.assert_array_equal(first, _propose(agent, space, belief, jax.random.key(7), count=2))


def test_ucb1_batches_spread_over_unpulled_arms_and_count_pending():
    agent = UCB1Bandit()
    space = _space(4)
    belief = agent.init_belief(space, 0)
    batch = _propose(agent, space, belief, jax.random.key(0), count=3, pending=np.eye(4)[[3]])
    assert sorted(np.argmax(batch, axis=1).tolist()) == [0, 1, 2]


@pytest.mark.parametrize("policy", POLICIES)
def test_unsupported_spaces_say_why(policy):
    agent = policy()
    box = DesignSpace.build([{"name": "x", "low": 0, "high": 1}])
    two = DesignSpace.build(
        [{"name": n, "type": "categorical", "choices": ["a", "b"]} for n in ("p", "q")]
    )
    pool = DesignSpace.build(
        [{"name": "arm", "type": "categorical", "choices": ["a", "b"]}],
        candidates=[{"arm": "a"}, {"arm": "b"}],
    )
    for space in (box, two, pool):
        assert agent.unsupported_reason(space)
    assert agent.unsupported_reason(_space()) is None


def test_outcomes_must_be_binary():
    agent = ThompsonBandit()
    space = _space()
    with pytest.raises(ValueError, match="binary"):
        agent.update(space, agent.init_belief(space, 0), np.eye(ARMS)[0], 0.5)


def test_summary_tracks_counts_and_the_last_pull():
    agent = BayesUCBBandit()
    space = _space()
    belief = agent.init_belief(space, 0)
    prior = agent.summarize(space, belief, np.eye(ARMS))
    for y in (1.0, 1.0, 1.0, 0.0):
        belief = agent.update(space, belief, np.eye(ARMS)[0], y)
    summary = agent.summarize(space, belief, np.eye(ARMS))
    assert summary.step == 4
    assert summary.entropy < prior.entropy
    assert summary.consecutive_kl > 0.0
    np.testing.assert_allclose(summary.mean, [4 / 6, 0.5, 0.5])
    # the last failure came after three successes: -log(1 - 4/5)
    assert summary.ood_score == pytest.approx(-np.log(1 / 5))
