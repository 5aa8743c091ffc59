"""The fourier prior: shapes, determinism, batching, bounds, the prior and its optimum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from simulators.fourier import Fourier, components, optimum, value

KEY = jax.random.key(0)
values_at = jax.jit(jax.vmap(value, (None, 0)))  # one task, many points
optima = jax.jit(jax.vmap(optimum))  # many tasks


def batch(env, n, key=KEY):
    return jax.jit(jax.vmap(env.sample_task))(jax.random.split(key, n))


@pytest.mark.parametrize("dims", [1, 2, 6, 8])
def test_shapes_and_dtypes(dims):
    env = Fourier(dims=dims)
    task = env.sample_task(KEY)
    assert task.offset.shape == (dims,) and task.amplitude.shape == (dims, 2)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(task))
    state, first = env.reset(KEY, task)
    assert first.observation.shape == (1,) and first.reward.dtype == jnp.float32
    state, ts = jax.jit(env.step)(KEY, state, jnp.full((dims,), 0.5), task)
    assert ts.observation.shape == (1,) and ts.observation.dtype == jnp.float32
    assert ts.reward.shape == () and ts.reward.dtype == jnp.float32
    assert ts.episode_end.dtype == jnp.bool_ and ts.task_end.dtype == jnp.bool_


def test_sampling_is_determined_by_the_key():
    env = Fourier(dims=3)
    same = jax.tree.map(np.array_equal, env.sample_task(KEY), env.sample_task(KEY))
    assert all(jax.tree.leaves(same))
    other = env.sample_task(jax.random.key(1))
    assert not np.array_equal(env.sample_task(KEY).offset, other.offset)


def test_every_step_is_an_episode_and_the_task_ends_at_the_horizon():
    env = Fourier(dims=2, horizon=7)
    task = env.sample_task(KEY)
    state, _ = env.reset(KEY, task)

    def body(state, x):
        state, ts = env.step(KEY, state, x, task)
        return state, ts

    xs = jax.random.uniform(KEY, (9, 2))
    _, ts = jax.lax.scan(body, state, xs)
    assert ts.episode_end.all()
    assert ts.task_end.tolist() == [False] * 6 + [True] * 3
    np.testing.assert_allclose(ts.reward, values_at(task, xs), rtol=1e-6)
    np.testing.assert_array_equal(ts.observation[:, 0], ts.reward)


def test_vmap_over_tasks_matches_one_at_a_time():
    env = Fourier(dims=4)
    tasks = batch(env, 4)
    xs = jax.random.uniform(jax.random.key(3), (4, 4))
    states, _ = jax.vmap(env.reset)(jax.random.split(KEY, 4), tasks)
    _, ts = jax.jit(jax.vmap(env.step, (None, 0, 0, 0)))(KEY, states, xs, tasks)
    one = [jax.jit(value)(jax.tree.map(lambda a, i=i: a[i], tasks), xs[i]) for i in range(4)]
    np.testing.assert_allclose(ts.reward, one, rtol=1e-6)


@given(seed=st.integers(0, 2**31 - 1), harmonic=st.booleans())
def test_rewards_stay_within_the_amplitude_bounds(seed, harmonic):
    env = Fourier(dims=3, harmonic=harmonic)
    key_task, key_x = jax.random.split(jax.random.key(seed))
    task = env.sample_task(key_task)
    r = values_at(task, jax.random.uniform(key_x, (64, 3)))
    spread = jnp.sum(task.amplitude, axis=-1)
    assert (r <= jnp.mean(task.offset + spread) + 1e-6).all()
    assert (r >= jnp.mean(task.offset - spread) - 1e-6).all()
    assert (task.amplitude >= 0.1).all() and (task.amplitude <= 1.1).all()


def test_prior_matches_the_printed_parameterisation():
    """r(0.3) over many tasks has the mean and variance of the raw DESIGN.md formula with
    a ~ U[0.1, 1.1], phi, c ~ U[0, pi] (checks the folding of c and phi into one phase)."""
    n, x = 8000, 0.3
    tasks = batch(Fourier(dims=1), n)
    ours = np.asarray(jax.jit(jax.vmap(value, (0, None)))(tasks, jnp.array([x])))
    rng = np.random.default_rng(0)
    a = rng.uniform(0.1, 1.1, (n, 3))
    phi, c = rng.uniform(0, np.pi, (n, 2)), rng.uniform(0, np.pi, (n, 2))
    k = np.array([1.0, 2.0])
    raw = a[:, 0] + np.sum(a[:, 1:] * np.cos(2 * np.pi * k * (x - c) - phi), axis=1)
    se = np.sqrt(ours.var() / n + raw.var() / n)
    assert abs(ours.mean() - raw.mean()) < 4 * se
    assert abs(ours.var() / raw.var() - 1) < 0.1


def _brute_force_optimum(task, points=100_001):
    """float64 per-dimension grid maximisation of the task's own formula."""
    grid = np.linspace(0.0, 1.0, points)
    amp, phase = np.float64(task.amplitude), np.float64(task.phase)
    freq = np.float64(task.frequency)
    waves = amp[..., None] * np.cos(2 * np.pi * (freq[:, None] * grid - phase[..., None]))
    f = np.float64(task.offset)[:, None] + waves.sum(axis=-2)  # [D, points]
    return f.max(axis=1).mean()


@pytest.mark.parametrize(("dims", "harmonic"), [(1, True), (4, True), (2, False)])
def test_optimum_is_exact_to_1e6_against_brute_force(dims, harmonic):
    env = Fourier(dims=dims, harmonic=harmonic)
    tasks = batch(env, 40, jax.random.key(dims))
    x_star, r_star = optima(tasks)
    assert x_star.shape == (40, dims) and r_star.dtype == jnp.float32
    assert ((x_star >= 0) & (x_star <= 1)).all()
    np.testing.assert_allclose(jax.vmap(value)(tasks, x_star), r_star, atol=1e-6)
    for i in range(40):
        task = jax.tree.map(lambda a, i=i: np.asarray(a[i]), tasks)
        assert abs(float(r_star[i]) - _brute_force_optimum(task)) < 1e-6


def test_printed_form_optimum_has_a_closed_form():
    """With one shared frequency f_i is a single sinusoid over a full period, so its max
    is a_0 plus the modulus of the phasor sum."""
    tasks = batch(Fourier(dims=2, harmonic=False), 50)
    _, r_star = optima(tasks)
    phasor = np.sum(tasks.amplitude * np.exp(2j * np.pi * np.float64(tasks.phase)), axis=-1)
    np.testing.assert_allclose(r_star, np.mean(tasks.offset + np.abs(phasor), axis=-1), atol=1e-6)


def test_components_are_separable():
    task = Fourier(dims=3).sample_task(KEY)
    x = jnp.array([0.1, 0.5, 0.9])
    moved = x.at[1].set(0.7)
    np.testing.assert_array_equal(components(task, x)[::2], components(task, moved)[::2])
