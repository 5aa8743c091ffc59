"""A check both continuous trained agents share: the lab's units do not matter."""

import jax
import numpy as np
import pytest

from agents.space import DesignSpace
from simulators import fourier


def assert_units_do_not_matter(agent, budget) -> None:
    """Outcomes reported as ``30 y + 40`` leave the belief and every proposal unchanged,
    and the predictive comes back in the campaign's units."""
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(2)]
    )
    task = fourier.Fourier(dims=2).sample_task(jax.random.key(8))
    query = np.array([[0.2, 0.7], [0.9, 0.1]])
    units = {"y": lambda y: y, "30 y + 40": lambda y: 30 * y + 40}
    beliefs = {name: agent.init_belief(space, seed=0) for name in units}
    for step in range(6):
        key = jax.random.key(step)
        points = {
            name: agent.propose(space, b, np.zeros((0, 2)), 1, budget, key).points
            for name, b in beliefs.items()
        }
        np.testing.assert_allclose(points["30 y + 40"], points["y"], atol=1e-6)
        x = points["y"][0]
        y = float(fourier.value(task, jax.numpy.asarray(x)))
        beliefs = {name: agent.update(space, beliefs[name], x, to(y)) for name, to in units.items()}
    np.testing.assert_allclose(
        beliefs["30 y + 40"]["mean"], beliefs["y"]["mean"], rtol=1e-4, atol=1e-5
    )
    plain, scaled = (agent.summarize(space, beliefs[name], query) for name in units)
    np.testing.assert_allclose(scaled.mean, 30 * plain.mean + 40, rtol=1e-4)
    np.testing.assert_allclose(scaled.std, 30 * plain.std, rtol=1e-4)
    assert scaled.ood_score == pytest.approx(plain.ood_score, rel=1e-4, abs=1e-4)
