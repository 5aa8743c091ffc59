"""A check both continuous trained agents share: the hosted OOD score matches the trace."""

import numpy as np
import pytest

from agents.belief import ood


def assert_ring_score_matches_trace(agent, space, seed: int = 4, raw_ring: bool = False) -> None:
    """After one observation more than the ring holds (the oldest overwritten), the ring
    holds the last ``window`` outcomes (as reported where ``raw_ring``, else standardised
    with the prior's statistics) and the score equals what ``ood.trace_scores`` gives the
    same campaign in order."""
    window = agent.ood["window"]
    g = agent.group(space)
    belief = agent.init_belief(space, seed=0)
    rng = np.random.default_rng(seed)
    actions, outcomes = [], []
    for _ in range(window + 1):
        x, y = rng.uniform(size=space.frame_dim), float(rng.normal())
        actions.append(agent.action_vector(space, x))
        outcomes.append(y if raw_ring else (y - g.outcome_mean) / g.outcome_std)
        belief = agent.update(space, belief, x, y)
    recent = np.asarray(outcomes[-window:], np.float32)
    np.testing.assert_allclose(np.sort(belief["recent_y"]), np.sort(recent), rtol=1e-6)
    expected = ood.trace_scores(agent.ood, np.asarray(actions)[None], np.asarray(outcomes)[None])
    assert agent.ood_score(belief) == pytest.approx(expected[0, -1], rel=1e-3, abs=1e-3)
    query = np.zeros((1, space.frame_dim))
    assert agent.summarize(space, belief, query).ood_score == agent.ood_score(belief)
