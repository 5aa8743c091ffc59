"""A check both continuous trained agents share: the lab's units do not matter."""

import jax
import numpy as np
import pytest

from agents.space import DesignSpace
from simulators import fourier


def assert_units_do_not_matter(agent, budget) -> None:
    """Outcomes reported as ``30 y + 40``, or as ``y + 1e6`` (whose variation float32 would
    round away), leave the belief and every proposal unchanged, and the predictive comes back
    in the campaign's units."""
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(2)]
    )
    task = fourier.Fourier(dims=2).sample_task(jax.random.key(8))
    query = np.array([[0.2, 0.7], [0.9, 0.1]])
    units = {"y": (1.0, 0.0), "30 y + 40": (30.0, 40.0), "y + 1e6": (1.0, 1e6)}
    beliefs = {name: agent.init_belief(space, seed=0) for name in units}
    for step in range(6):
        key = jax.random.key(step)
        points = {
            name: agent.propose(space, b, np.zeros((0, 2)), 1, budget, key).points
            for name, b in beliefs.items()
        }
        for name in units:
            np.testing.assert_allclose(points[name], points["y"], atol=1e-6, err_msg=name)
        x = points["y"][0]
        y = float(fourier.value(task, jax.numpy.asarray(x)))
        beliefs = {
            name: agent.update(space, beliefs[name], x, a * y + b) for name, (a, b) in units.items()
        }
    plain = agent.summarize(space, beliefs["y"], query)
    for name, (a, b) in units.items():
        np.testing.assert_allclose(
            beliefs[name]["mean"], beliefs["y"]["mean"], rtol=1e-4, atol=1e-5, err_msg=name
        )
        scaled = agent.summarize(space, beliefs[name], query)
        np.testing.assert_allclose((scaled.mean - b) / a, plain.mean, rtol=1e-4, err_msg=name)
        np.testing.assert_allclose(scaled.std / a, plain.std, rtol=1e-4, err_msg=name)
        assert scaled.ood_score == pytest.approx(plain.ood_score, rel=1e-4, abs=1e-4), name
