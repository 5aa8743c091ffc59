"""rl2-gridworld: the driver, the exact-belief explorer, a tiny PPO run, checkpoints and the
shipped agent."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.baselines.gridworld import explorer, explorer_carry, random_moves
from agents.networks.model import initial_carry
from agents.training import gridworld as grid
from simulators.gridworld import GridTask

TINY = grid.GridConfig(batch=32, features=16, latent_dim=8, widths=(16,))


def _task(start, goal) -> GridTask:
    return GridTask(jnp.array(start, jnp.int32), jnp.array(goal, jnp.int32))


def test_play_records_a_whole_task_and_returns_split_by_episode():
    config = grid.GridConfig()
    env = config.env()
    tasks = grid.held_out_tasks(config, 16, seed=3)
    played = grid.play_many(env, random_moves, (), tasks, jax.random.key(0))
    assert played.reward.shape == (16, env.horizon)
    assert played.decision.action.shape == (16, env.horizon)
    returns = np.asarray(grid.episode_returns(env, played))
    assert returns.shape == (16, env.episodes)
    live = ~np.asarray(played.inputs.over)
    np.testing.assert_allclose(returns.sum(1), (np.asarray(played.reward) * live).sum(1))
    assert np.all(np.asarray(played.inputs.reset)[:, 0])
    assert not np.any(np.asarray(played.inputs.reset)[:, 1:])


def test_explorer_finds_a_near_goal_then_walks_the_shortest_path_every_episode():
    config = grid.GridConfig()
    env = config.env()
    task = _task([0, 0], [0, 2])
    played = grid.play(env, explorer, explorer_carry(config.size), task, jax.random.key(0))
    returns = np.asarray(grid.episode_returns(env, played))
    assert returns[0] > 0  # found in episode 1
    np.testing.assert_allclose(returns[1:], 1.0 / 2.0)  # then the 2-step path each time


def test_explorer_is_near_the_time_limit_bound_and_far_above_random():
    """10 moves reach at most 10 of the 24 possible goal tiles: success <= 10/24 per task."""
    config = grid.GridConfig()
    env = config.env()
    assert env.first_episode_success_bound == 10 / 24
    tasks = grid.held_out_tasks(config, 256, seed=5)
    smart = grid.evaluate_policy(env, explorer, explorer_carry(5), tasks, jax.random.key(1))
    blind = grid.evaluate_policy(env, random_moves, (), tasks, jax.random.key(1))
    success = smart["first_episode_success"].mean()
    assert 0.3 < success < env.first_episode_success_bound + 3 * np.sqrt(0.25 / 256)
    assert smart["later_return"].mean() > 0.85 * smart["oracle_later_return"].mean()
    assert blind["later_return"].mean() < 0.5 * smart["later_return"].mean()


@pytest.fixture(scope="module")
def tiny_run():
    update = grid.make_update(TINY)
    state = grid.init_train_state(TINY, jax.random.key(0))
    start = state
    history = []
    for i in range(30):
        state, metrics = update(state, jax.random.key(i + 1))
        history.append(jax.device_get(metrics))
    return start, state, history


def test_tiny_run_shapes_hold_and_the_value_loss_falls(tiny_run):
    start, state, history = tiny_run
    assert int(state.step) == 30
    shapes = lambda params: [x.shape for x in jax.tree.leaves(params)]
    assert shapes(start.params) == shapes(state.params)
    values = np.array([m.value_loss for m in history])
    assert np.all(np.isfinite(values))
    assert values[-5:].mean() < values[:5].mean()
    returns = np.array([m.task_return for m in history])
    assert returns[-10:].mean() > returns[:10].mean()


def test_decay_anneals_the_learning_rate_and_the_entropy_bonus():
    """Decayed to 0 over one iteration: the first update moves the parameters and pays the
    entropy bonus, the second does neither. Without decay both stay constant."""
    assert grid.decay_factor(TINY)(10**6) == 1.0
    config = dataclasses.replace(TINY, decay_updates=1, final_fraction=0.0)
    update = grid.make_update(config)
    first = grid.init_train_state(config, jax.random.key(0))
    second, early = update(first, jax.random.key(1))
    third, late = update(second, jax.random.key(2))
    moved = lambda a, b: any(
        not np.array_equal(x, y)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
    assert moved(first.params, second.params)
    assert not moved(second.params, third.params)
    ppo = config.ppo
    without_bonus = lambda m: m.policy_loss + ppo.value_scale * m.value_loss
    np.testing.assert_allclose(
        early.loss, without_bonus(early) - ppo.entropy_scale * early.entropy, atol=1e-6
    )
    assert early.entropy > 0.1
    np.testing.assert_allclose(late.loss, without_bonus(late), atol=1e-6)


def test_checkpoint_round_trip(tiny_run, tmp_path):
    _, state, _ = tiny_run
    path = tmp_path / "rl2-gridworld.msgpack"
    grid.save_checkpoint(path, TINY, state.params, {"hyperparameters": TINY.to_json()})
    config, params = grid.load_checkpoint(path)
    assert config == TINY
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_shipped_agent_loads_and_beats_random_on_fresh_tasks():
    config, params = grid.load_checkpoint()
    env = config.env()
    tasks = grid.held_out_tasks(config, 128, seed=11)
    policy = grid.network_policy(config, params)
    carry = initial_carry(config.network())
    ours = grid.evaluate_policy(env, policy, carry, tasks, jax.random.key(2))
    blind = grid.evaluate_policy(env, random_moves, (), tasks, jax.random.key(2))
    assert ours["later_return"].mean() > 2 * blind["later_return"].mean()
    assert ours["first_episode_success"].mean() > blind["first_episode_success"].mean()


def test_laplace_trace_markov_entropy_never_rises(tiny_run):
    """The Markov precision only adds J J^T terms, so its entropy cannot grow; the KL of a
    belief to its predecessor is non-negative."""
    _, state, _ = tiny_run
    env = TINY.env()
    tasks = grid.held_out_tasks(TINY, 4, seed=7)
    policy = grid.network_policy(TINY, state.params)
    played = grid.play_many(env, policy, initial_carry(TINY.network()), tasks, jax.random.key(3))
    trace = jax.vmap(lambda p: grid.laplace_trace(TINY, state.params, p))(played)
    entropy, kl = np.asarray(trace.entropy), np.asarray(trace.consecutive_kl)
    assert entropy.shape == kl.shape == (4, env.horizon)
    assert np.all(np.diff(entropy, axis=1) <= 1e-3)
    assert np.all(kl >= -1e-3)
