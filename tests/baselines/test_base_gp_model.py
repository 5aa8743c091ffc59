"""The JAX GP against closed-form float64 posteriors, and its fitting, fantasies and samples."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize, stats

from agents.baselines import gp_model
from agents.baselines.gp_model import GPParams


def _matern52_numpy(x1, x2, lengthscale):
    r = np.sqrt(5.0 * np.sum(((x1[:, None] - x2[None]) / lengthscale) ** 2, axis=-1))
    return (1.0 + r + r**2 / 3.0) * np.exp(-r)


def _params(lengthscale, noise) -> GPParams:
    return GPParams(jnp.log(jnp.asarray(lengthscale, jnp.float32)), jnp.log(jnp.float32(noise)))


def _problem(n=7, dim=3, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(size=(n, dim))
    y = np.sin(4 * x).sum(axis=1)
    return x, (y - y.mean()) / y.std()


def test_capacity_buckets_are_powers_of_two_from_eight():
    assert [gp_model.capacity(n) for n in (0, 1, 8, 9, 16, 17, 40)] == [8, 8, 8, 16, 16, 32, 64]


def test_padded_posterior_matches_an_explicit_float64_solve():
    x, y = _problem()
    lengthscale, noise = np.array([0.3, 0.5, 0.8]), 0.01
    post = gp_model.condition(_params(lengthscale, noise), gp_model.pad(x, y, 16))
    xq = np.random.default_rng(1).uniform(size=(10, 3))
    mean, var = gp_model.predict(post, jnp.asarray(xq, jnp.float32))

    gram = _matern52_numpy(x, x, lengthscale) + noise * np.eye(len(x))
    cross = _matern52_numpy(xq, x, lengthscale)
    expected_mean = cross @ np.linalg.solve(gram, y)
    expected_cov = _matern52_numpy(xq, xq, lengthscale) - cross @ np.linalg.solve(gram, cross.T)
    np.testing.assert_allclose(mean, expected_mean, atol=1e-4)
    np.testing.assert_allclose(var, np.diag(expected_cov), atol=1e-4)
    cov = gp_model.covariance(post, jnp.asarray(xq, jnp.float32))
    np.testing.assert_allclose(cov, expected_cov, atol=1e-4)

    log_ml = gp_model.log_marginal_likelihood(post.params, post.data)
    expected = stats.multivariate_normal(np.zeros(len(x)), gram).logpdf(y)
    assert float(log_ml) == pytest.approx(expected, abs=1e-3)


def test_one_observation_in_one_dimension():
    noise = 0.1
    post = gp_model.condition(
        _params([0.2], noise), gp_model.pad(np.array([[0.5]]), np.array([1.0]), 8)
    )
    mean, var = gp_model.predict(post, jnp.array([[0.5], [0.9]]))
    assert float(mean[0]) == pytest.approx(1.0 / (1.0 + noise), rel=1e-5)
    assert float(var[0]) == pytest.approx(1.0 - 1.0 / (1.0 + noise), rel=1e-4)
    far = _matern52_numpy(np.array([[0.9]]), np.array([[0.5]]), 0.2)[0, 0]
    assert float(mean[1]) == pytest.approx(far / (1.0 + noise), rel=1e-4)


def _loss(params: GPParams, data) -> jax.Array:
    n = jnp.sum(data.mask)
    return -(gp_model.log_marginal_likelihood(params, data) + gp_model.log_prior(params)) / n


def test_fit_reaches_the_optimum_that_lbfgs_finds():
    x, y = _problem(n=12, dim=2, seed=3)
    data = gp_model.pad(x, y, 16)
    fitted = gp_model.fit(data, jax.random.key(0), gp_model.default_params(2))
    ours = float(_loss(fitted, data))

    value_and_grad = jax.jit(jax.value_and_grad(_loss))

    def objective(theta):
        theta = theta.astype(np.float32)
        params = GPParams(jnp.asarray(theta[:2]), jnp.asarray(theta[2]))
        value, grad = value_and_grad(params, data)
        return float(value), np.concatenate([np.ravel(g) for g in grad]).astype(float)

    bounds = [gp_model.LOG_LENGTHSCALE_BOUNDS] * 2 + [gp_model.LOG_NOISE_BOUNDS]
    rng = np.random.default_rng(0)
    best = min(
        optimize.minimize(
            objective,
            rng.uniform([-3, -3, -8], [0.5, 0.5, -2]),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
        ).fun
        for _ in range(4)
    )
    assert ours <= best + 0.02
    assert ours < float(_loss(gp_model.default_params(2), data))


def test_kriging_believer_keeps_the_mean_and_removes_the_variance():
    x, y = _problem()
    post = gp_model.condition(_params([0.3, 0.5, 0.8], 1e-4), gp_model.pad(x, y, 16))
    xq = jnp.array([[0.2, 0.7, 0.4]])
    mean, var = gp_model.predict(post, xq)
    fantasised = gp_model.believe(post, xq[0])
    mean_after, var_after = gp_model.predict(fantasised, xq)
    assert float(jnp.sum(fantasised.data.mask)) == len(x) + 1
    assert float(mean_after[0]) == pytest.approx(float(mean[0]), abs=1e-3)
    assert float(var_after[0]) < 2e-4 < float(var[0])


def test_joint_samples_have_the_posterior_moments():
    x, y = _problem(n=5, dim=1)
    post = gp_model.condition(_params([0.2], 1e-3), gp_model.pad(x, y, 8))
    xq = jnp.linspace(0.0, 1.0, 6)[:, None]
    keys = jax.random.split(jax.random.key(0), 4000)
    samples = jax.jit(jax.vmap(lambda k: gp_model.sample_joint(post, xq, k)))(keys)
    mean, _ = gp_model.predict(post, xq)
    cov = gp_model.covariance(post, xq)
    np.testing.assert_allclose(samples.mean(0), mean, atol=0.05)
    np.testing.assert_allclose(np.cov(np.asarray(samples).T), cov, atol=0.05)


def test_log_prior_is_botorchs_lognormal_density_of_the_values():
    """Differences of ``log_prior`` are those of LogNormal log-densities of the length-scales
    and the noise variance (not of their logs)."""
    dim = 3
    loc = np.sqrt(2.0) + 0.5 * np.log(dim)

    def reference(lengthscale, noise):
        return stats.lognorm(s=np.sqrt(3.0), scale=np.exp(loc)).logpdf(
            lengthscale
        ).sum() + stats.lognorm(s=1.0, scale=np.exp(-4.0)).logpdf(noise)

    a, b = ([0.1, 0.4, 2.0], 1e-3), ([0.9, 0.05, 0.3], 0.2)
    ours = float(gp_model.log_prior(_params(*a)) - gp_model.log_prior(_params(*b)))
    assert ours == pytest.approx(reference(*a) - reference(*b), abs=1e-3)


def test_fit_from_a_warm_start_keeps_a_better_start():
    """The first start is the given one: an optimum handed in is not lost to the restarts."""
    x, y = _problem(n=12, dim=2, seed=3)
    data = gp_model.pad(x, y, 16)
    fitted = gp_model.fit(data, jax.random.key(0), gp_model.default_params(2))
    again = gp_model.fit(data, jax.random.key(1), fitted, restarts=2, steps=10)
    assert float(_loss(again, data)) <= float(_loss(fitted, data)) + 1e-4
