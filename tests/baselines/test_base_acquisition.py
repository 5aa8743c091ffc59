"""log-EI against Monte Carlo and the naive formula; the box optimiser against a grid."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from agents.baselines import acquisition, gp_model
from agents.baselines.gp_model import GPParams


@pytest.mark.parametrize(("mean", "std", "best"), [(0.0, 1.0, 0.0), (0.3, 0.5, 1.0), (-1, 2, 1.5)])
def test_log_ei_matches_a_monte_carlo_estimate(mean, std, best):
    draws = np.random.default_rng(0).normal(mean, std, size=400_000)
    improvement = np.maximum(draws - best, 0.0)
    standard_error = improvement.std() / np.sqrt(len(draws))
    ei = np.exp(float(acquisition.log_expected_improvement(mean, std, best)))
    assert abs(ei - improvement.mean()) < 4 * standard_error


def test_log_ei_matches_the_naive_formula_where_it_is_stable():
    z = np.linspace(-8.0, 6.0, 57)
    naive = stats.norm.pdf(z) + z * stats.norm.cdf(z)  # float64
    ours = jax.jit(acquisition.log_h)(jnp.asarray(z, jnp.float32))
    np.testing.assert_allclose(ours, np.log(naive), rtol=2e-5, atol=2e-6)


def test_log_ei_stays_finite_and_increasing_deep_in_the_tail():
    z = -np.logspace(0.0, 4.0, 60)[::-1]  # -1e4 .. -1
    values = jax.jit(acquisition.log_h)(jnp.asarray(z, jnp.float32))
    grads = jax.jit(jax.vmap(jax.grad(acquisition.log_h)))(jnp.asarray(z, jnp.float32))
    assert np.all(np.isfinite(values)) and np.all(np.diff(np.asarray(values)) > 0)
    assert np.all(np.isfinite(grads)) and np.all(np.asarray(grads) > 0)
    # Mills-ratio asymptote log h(z) ~ -z^2/2 - log(2 pi)/2 - 2 log|z| - 3/z^2
    asymptote = -0.5 * z**2 - 0.5 * np.log(2 * np.pi) - 2 * np.log(-z) - 3 / z**2
    deep = z < -40
    np.testing.assert_allclose(np.asarray(values)[deep], asymptote[deep], rtol=1e-6)


def _posterior_1d():
    x = np.array([[0.1], [0.35], [0.6], [0.9]])
    y = np.array([-0.5, 1.0, 0.2, -1.0])
    params = GPParams(jnp.log(jnp.array([0.15])), jnp.log(jnp.float32(1e-3)))
    return gp_model.condition(params, gp_model.pad(x, y, 8)), x, y


@pytest.mark.parametrize("kind", ["ei", "ucb"])
def test_multistart_ascent_finds_the_grid_maximum(kind):
    post, x, y = _posterior_1d()
    grid = jnp.linspace(0.0, 1.0, 4001)[:, None]
    best_on_grid = float(jnp.max(acquisition.evaluate(post, grid, kind, 2.0)))
    incumbent = jnp.asarray(x[np.argmax(y)], jnp.float32)
    _, values = acquisition.maximize(post, incumbent, jax.random.key(0), kind)
    assert float(jnp.max(values)) == pytest.approx(best_on_grid, abs=1e-3)
