"""The exact DP against known values, brute-force expectimax and its own simulated return."""

from fractions import Fraction
from functools import cache

import jax
import numpy as np
import pytest

from agents.base import PlanningBudget
from agents.baselines.bayes_optimal import BayesOptimalBanditAgent, bayes_optimal_value
from agents.space import DesignSpace


def _bandit_space(arms: int) -> DesignSpace:
    return DesignSpace.build([{"name": "arm", "type": "categorical", "choices": list(range(arms))}])


@pytest.mark.parametrize(
    ("arms", "horizon", "expected"),
    [(2, 10, 16861 / 2800), (2, 50, 31.996712), (5, 20, 14.287338)],
)
def test_reproduces_the_published_values(arms, horizon, expected):
    assert bayes_optimal_value(arms, horizon) == pytest.approx(expected, abs=5e-7)


def test_two_arms_ten_pulls_is_the_exact_fraction():
    assert Fraction(bayes_optimal_value(2, 10)).limit_denominator(10**5) == Fraction(16861, 2800)


def _expectimax(counts: tuple[tuple[int, int], ...], remaining: int, a: float, b: float) -> float:
    """Full expectimax over histories: no symmetry, no memoisation on exchangeable states."""
    if remaining == 0:
        return 0.0
    best = -np.inf
    for arm, (s, f) in enumerate(counts):
        p = (a + s) / (a + b + s + f)
        win = counts[:arm] + ((s + 1, f),) + counts[arm + 1 :]
        loss = counts[:arm] + ((s, f + 1),) + counts[arm + 1 :]
        value = p * (1 + _expectimax(win, remaining - 1, a, b)) + (1 - p) * _expectimax(
            loss, remaining - 1, a, b
        )
        best = max(best, value)
    return best


@pytest.mark.parametrize("arms", [2, 3])
@pytest.mark.parametrize("horizon", [1, 2, 3, 4])
@pytest.mark.parametrize(("a", "b"), [(1.0, 1.0), (2.0, 0.5)])
def test_matches_brute_force_enumeration(arms, horizon, a, b):
    root = ((0, 0),) * arms
    assert bayes_optimal_value(arms, horizon, a, b) == pytest.approx(
        _expectimax(root, horizon, a, b), rel=1e-12
    )


def test_root_action_values_are_the_optimal_value():
    agent = BayesOptimalBanditAgent(horizon=12)
    space = _bandit_space(3)
    belief = agent.init_belief(space, 0)
    rng = np.random.default_rng(0)
    scores = agent.arm_scores(belief["successes"], belief["failures"], belief, rng)
    np.testing.assert_allclose(scores, bayes_optimal_value(3, 12), rtol=1e-12)


def test_prefers_the_arm_with_the_better_record():
    agent = BayesOptimalBanditAgent(horizon=10)
    space = _bandit_space(2)
    belief = agent.init_belief(space, 0)
    for x, y in [([1, 0], 1.0), ([1, 0], 1.0), ([0, 1], 0.0)]:
        belief = agent.update(space, belief, np.array(x, float), y)
    proposal = agent.propose(
        space, belief, np.zeros((0, 2)), 1, PlanningBudget(), jax.random.key(1)
    )
    np.testing.assert_array_equal(proposal.points, [[1.0, 0.0]])


@cache
def _simulated_returns(campaigns: int, arms: int, horizon: int) -> np.ndarray:
    agent = BayesOptimalBanditAgent(horizon=horizon)
    space = _bandit_space(arms)
    rng = np.random.default_rng(0)
    no_pending = np.zeros((0, arms))
    returns = np.zeros(campaigns)
    for c in range(campaigns):
        p = rng.uniform(size=arms)  # the Beta(1, 1) prior
        belief = agent.init_belief(space, c)
        for t in range(horizon):
            key = jax.random.key(c * horizon + t)
            x = agent.propose(space, belief, no_pending, 1, PlanningBudget(), key).points[0]
            y = float(rng.uniform() < p[int(np.argmax(x))])
            belief = agent.update(space, belief, x, y)
            returns[c] += y
    return returns


def test_simulated_return_agrees_with_the_dp_value():
    returns = _simulated_returns(400, 2, 10)
    standard_error = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - bayes_optimal_value(2, 10)) < 3 * standard_error


def test_refuses_intractable_horizons_up_front():
    assert BayesOptimalBanditAgent(horizon=50).unsupported_reason(_bandit_space(5)) is not None
    assert BayesOptimalBanditAgent(horizon=20).unsupported_reason(_bandit_space(5)) is None
    with pytest.raises(ValueError, match="too large"):
        bayes_optimal_value(5, 50)
