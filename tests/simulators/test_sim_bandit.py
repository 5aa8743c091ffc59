"""The bandit prior: Beta and Dirichlet moments, Bernoulli rewards, the task boundary."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from simulators.bandit import Bandit, arm_means, best_arm_value

KEY = jax.random.key(0)
N = 20_000


def tasks_of(env):
    return jax.jit(jax.vmap(env.sample_task))(jax.random.split(KEY, N))


@pytest.mark.parametrize(("a", "b"), [(1.0, 1.0), (2.0, 5.0)])
def test_beta_prior_moments(a, b):
    p = np.asarray(arm_means(tasks_of(Bandit(arms=5, prior="beta", a=a, b=b))))
    mean, var = a / (a + b), a * b / ((a + b) ** 2 * (a + b + 1))
    assert p.shape == (N, 5) and ((p >= 0) & (p <= 1)).all()
    np.testing.assert_allclose(p.mean(axis=0), mean, atol=4 * np.sqrt(var / N))
    np.testing.assert_allclose(p.var(axis=0), var, rtol=0.05)
    assert abs(np.corrcoef(p[:, 0], p[:, 1])[0, 1]) < 4 / np.sqrt(N)  # independent arms


@pytest.mark.parametrize("alpha", [0.2, 1.0])
def test_dirichlet_prior_moments(alpha):
    p = np.asarray(arm_means(tasks_of(Bandit(arms=4, prior="dirichlet", alpha=alpha))))
    total = 4 * alpha
    mean, var = alpha / total, alpha * (total - alpha) / (total**2 * (total + 1))
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(p.mean(axis=0), mean, atol=4 * np.sqrt(var / N))
    np.testing.assert_allclose(p.var(axis=0), var, rtol=0.06)


def test_rewards_are_bernoulli_draws_of_the_chosen_arm():
    env = Bandit(arms=3)
    task = env.sample_task(jax.random.key(7))
    state, _ = env.reset(KEY, task)
    arms = jnp.repeat(jnp.arange(3, dtype=jnp.int32), 8000)
    pull = jax.jit(jax.vmap(env.step, (0, None, 0, None)))
    _, ts = pull(jax.random.split(KEY, arms.shape[0]), state, arms, task)
    rewards = np.asarray(ts.reward).reshape(3, 8000)
    assert ts.reward.dtype == jnp.float32 and set(np.unique(rewards)) <= {0.0, 1.0}
    p = np.asarray(task.probability)
    assert (np.abs(rewards.mean(axis=1) - p) < 4 * np.sqrt(p * (1 - p) / 8000) + 1e-3).all()
    np.testing.assert_array_equal(ts.observation[:, 0], ts.reward)


def test_pulls_are_episodes_and_the_task_ends_at_the_horizon():
    env = Bandit(arms=2, horizon=4)
    task = env.sample_task(KEY)
    state, first = env.reset(KEY, task)
    assert not first.task_end
    _, ts = jax.lax.scan(
        lambda s, k: env.step(k, s, jnp.int32(0), task), state, jax.random.split(KEY, 5)
    )
    assert ts.episode_end.all() and ts.task_end.tolist() == [False] * 3 + [True] * 2


def test_best_arm_value_and_determinism():
    env = Bandit(arms=6, prior="dirichlet")
    task = env.sample_task(KEY)
    assert float(best_arm_value(task)) == float(task.probability.max())
    np.testing.assert_array_equal(task.probability, env.sample_task(KEY).probability)
    assert not np.array_equal(task.probability, env.sample_task(jax.random.key(1)).probability)
