"""The gp prior: shapes, determinism, prior moments and kernel, noise, the dense-search optimum."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from simulators.gp import GaussianProcess, value

KEY = jax.random.key(0)
values_over_tasks = jax.jit(jax.vmap(value, (0, None)))  # many tasks, one point


@functools.cache
def batch_sampler(env):
    return jax.jit(jax.vmap(env.sample_task))


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_shapes_dtypes_and_determinism(kernel):
    env = GaussianProcess(dims=3, kernel=kernel, features=64)
    task = env.sample_task(KEY)
    assert task.frequency.shape == (64, 3) and task.lengthscale.shape == (3,)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(task))
    again = env.sample_task(KEY)
    assert all(np.array_equal(a, b) for a, b in zip(task, again, strict=True))
    assert ((task.lengthscale >= 0.1 - 1e-6) & (task.lengthscale <= 0.5 + 1e-6)).all()
    state, _ = env.reset(KEY, task)
    _, ts = jax.jit(env.step)(KEY, state, jnp.full((3,), 0.25), task)
    assert ts.observation.shape == (1,) and ts.reward.dtype == jnp.float32
    assert float(ts.reward) == float(value(task, jnp.full((3,), 0.25)))


@pytest.mark.parametrize(
    ("kernel", "correlation"),
    [
        ("rbf", lambda r: np.exp(-0.5 * r**2)),
        ("matern52", lambda r: (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r)),
    ],
)
def test_prior_has_unit_variance_and_the_kernel_correlation(kernel, correlation):
    """Across tasks, f(x) ~ N(0, 1) and corr(f(x), f(x + d e_1)) = k(d / l)."""
    env = GaussianProcess(dims=2, kernel=kernel, features=128, lengthscales=(0.2, 0.2))
    tasks = batch_sampler(env)(jax.random.split(jax.random.key(1), 6000))
    here = np.asarray(values_over_tasks(tasks, jnp.array([0.3, 0.6])))
    assert abs(here.mean()) < 4 / np.sqrt(6000)
    assert abs(here.var() - 1) < 0.08
    for distance in (0.1, 0.2, 0.4):
        there = np.asarray(values_over_tasks(tasks, jnp.array([0.3 + distance, 0.6])))
        assert abs(np.corrcoef(here, there)[0, 1] - correlation(distance / 0.2)) < 0.04


def test_observation_noise_is_added_to_the_observation_not_the_reward():
    env = GaussianProcess(dims=1, noise_std=0.3)
    task = env.sample_task(KEY)
    state, _ = env.reset(KEY, task)
    step = jax.jit(jax.vmap(env.step, (0, None, None, None)))
    _, ts = step(jax.random.split(KEY, 4000), state, jnp.array([0.5]), task)
    noise = np.asarray(ts.observation[:, 0] - ts.reward)
    assert np.ptp(np.asarray(ts.reward)) == 0
    assert abs(noise.std() - 0.3) < 0.02 and abs(noise.mean()) < 0.03


@pytest.mark.parametrize("dims", [1, 2])
def test_optimum_beats_a_brute_force_grid(dims):
    env = GaussianProcess(dims=dims, kernel="matern52")
    tasks = batch_sampler(env)(jax.random.split(jax.random.key(dims), 4))
    x_star, f_star = jax.jit(jax.vmap(env.optimum))(tasks)
    axis = np.linspace(0, 1, 1001 if dims == 1 else 151)
    grid = jnp.asarray(np.stack(np.meshgrid(*[axis] * dims), -1).reshape(-1, dims), jnp.float32)
    on_grid = jax.jit(jax.vmap(jax.vmap(value, (None, 0)), (0, None)))(tasks, grid)
    assert ((x_star >= 0) & (x_star <= 1)).all()
    np.testing.assert_allclose(jax.vmap(value)(tasks, x_star), f_star, atol=1e-5)
    assert (f_star >= on_grid.max(axis=1) - 1e-4).all()
