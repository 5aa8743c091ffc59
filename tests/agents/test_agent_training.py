"""VariBAsED training: tiny runs whose losses fall, fixed shapes, targets, reward modes, resume."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.networks.model import NetworkConfig
from agents.training import buffer as replay
from agents.training.tasks import Features, advance, bandit_family, reward_for
from agents.training.train import load_state, save_state
from agents.training.varibased import VariBAsED, VariBAsEDConfig

TINY_NET = dict(features=8, state_size=4, num_layers=1, embed_widths=(16,), head_widths=(16,))
TINY = VariBAsEDConfig(
    envs_per_group=2,
    unroll=10,
    updates_per_iteration=4,
    batch_windows=8,
    burn_in=2,
    unroll_window=2,
    decode_window=2,
    buffer_age=3,
    particles=4,
    depth=1,
    elbo_samples=2,
)


@pytest.fixture(scope="module")
def bandit_run():
    family = bandit_family(arms=(2, 3), horizon=10)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    alg = VariBAsED(net, family, TINY)
    state = alg.init(jax.random.key(0))
    start = state
    history = []
    for _ in range(8):
        state, metrics = alg.iterate(state)
        history.append(jax.device_get(metrics))
    return alg, start, state, history


def test_tiny_run_losses_fall_and_shapes_hold(bandit_run):
    alg, start, state, history = bandit_run
    losses = np.array([m.loss for m in history])
    log_likelihood = np.array([m.log_likelihood for m in history])
    assert np.all(np.isfinite(losses))
    # the first iteration only fills the buffer past one window; compare early vs late
    assert losses[-2:].mean() < losses[1:3].mean() - 1.0
    assert log_likelihood[-2:].mean() > log_likelihood[1:3].mean()
    for a, b in zip(jax.tree.leaves(start.params), jax.tree.leaves(state.params), strict=True):
        assert a.shape == b.shape
    capacity = TINY.buffer_age * TINY.unroll
    assert int(state.buffer.filled) == capacity  # 8 segments of 10 wrapped a 30-step buffer
    assert state.buffer.data.atoms.shape == (alg.num_envs, capacity, TINY.particles, 3)
    np.testing.assert_allclose(np.asarray(state.buffer.data.probs).sum(-1), 1.0, atol=1e-5)
    windows = replay.sample_windows(state.buffer, jax.random.key(1), 3, TINY.window)
    assert windows.features.shape == (3, TINY.window, alg.family.state_dim)


def test_tasks_restart_with_a_reset_exactly_at_the_horizon(bandit_run):
    alg, _, state, _ = bandit_run
    data = jax.device_get(state.buffer.data)
    # every task is 10 steps: the step after each task end is a reset, and only those are
    ends, resets = data.task_end, data.reset
    np.testing.assert_array_equal(ends[:, :-1], resets[:, 1:])
    assert ends.mean() == pytest.approx(1 / alg.family.horizon)
    # arms beyond a task's k are never pulled
    arms = data.action.argmax(-1)
    k = np.where(data.features[..., 3 + 2] > 0, 3, 2)
    assert np.all(arms < k)


def test_value_targets_are_td_lambda_returns_mixed_with_planner_values():
    family = bandit_family(arms=(2,), horizon=3)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    alg = VariBAsED(net, family, dataclasses.replace(TINY, td_lambda=0.5, planner_value_mix=0.25))
    rewards = jnp.array([[1.0], [0.0], [1.0], [1.0]])
    ends = jnp.array([[False], [False], [True], [False]])
    planner = jnp.array([[0.5], [0.4], [0.3], [0.2]])
    bootstrap = jnp.array([0.7])
    transitions = alg_transitions(rewards, ends, planner)
    targets = np.asarray(alg._value_targets(transitions, bootstrap))[:, 0]
    g3 = 1.0 + 0.5 * 0.7 + 0.5 * 0.7
    g2 = 1.0
    g1 = 0.0 + 0.5 * 0.3 + 0.5 * g2
    g0 = 1.0 + 0.5 * 0.4 + 0.5 * g1
    returns = np.array([g0, g1, g2, g3])
    np.testing.assert_allclose(targets, 0.25 * planner[:, 0] + 0.75 * returns, rtol=1e-6)


def alg_transitions(rewards, ends, planner):
    return types.SimpleNamespace(reward=rewards, task_end=ends, planner_value=planner)


def test_best_found_reward_telescopes_to_the_best_outcome():
    features = Features(jnp.array(0), jnp.array(0.0), jnp.array(1.0), jnp.ones(2))
    total = 0.0
    for y in [-0.5, 0.3, 0.1, 1.2, 0.7]:
        total += float(reward_for(features, jnp.array(y)))
        features = advance(features, jnp.array(y))
    assert total == pytest.approx(1.2)
    cumulative = features._replace(best_found=jnp.array(0.0))
    assert float(reward_for(cumulative, jnp.array(-0.5))) == -0.5


def test_training_state_round_trip_resumes_identically(bandit_run, tmp_path):
    alg, _, state, _ = bandit_run
    path = tmp_path / "state.msgpack"
    save_state(path, state)
    restored = load_state(path, alg.init(jax.random.key(5)))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored), strict=True):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(a, b)
    next_a, metrics_a = alg.iterate(state)
    next_b, metrics_b = alg.iterate(restored)
    np.testing.assert_allclose(metrics_a.loss, metrics_b.loss, rtol=1e-6)
