"""The gridworld prior: tasks, walls, the 1/t goal reward, episode and task boundaries."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from simulators.gridworld import NUM_ACTIONS, GridTask, GridWorld, shortest_path

UP, DOWN, LEFT, RIGHT, STAY = range(NUM_ACTIONS)
KEY = jax.random.key(0)


def task(start, goal):
    return GridTask(jnp.array(start, jnp.int32), jnp.array(goal, jnp.int32))


@functools.cache
def batch_sampler(env):
    return jax.jit(jax.vmap(env.sample_task))


def sample_tasks(env, key, n):
    return batch_sampler(env)(jax.random.split(key, n))


def rollout(env, grid_task, actions):
    """Time steps [T] and the states after each step of a fixed action sequence."""
    state, _ = env.reset(KEY, grid_task)

    def body(state, action):
        state, ts = env.step(KEY, state, action, grid_task)
        return state, (state, ts)

    _, (states, ts) = jax.lax.scan(body, state, jnp.asarray(actions, jnp.int32))
    return states, ts


def test_start_and_goal_are_distinct_in_range_and_cover_the_grid():
    env = GridWorld(size=4)
    tasks = sample_tasks(env, KEY, 4000)
    assert tasks.start.dtype == jnp.int32 and tasks.start.shape == (4000, 2)
    assert (jnp.any(tasks.start != tasks.goal, axis=1)).all()
    assert ((tasks.goal >= 0) & (tasks.goal < 4)).all()
    goal_tiles = np.bincount(np.asarray(tasks.goal[:, 0] * 4 + tasks.goal[:, 1]), minlength=16)
    assert goal_tiles.min() > 4000 / 16 * 0.7  # uniform: ~250 each


def test_sampling_is_determined_by_the_key():
    env = GridWorld()
    a, b = env.sample_task(jax.random.key(5)), env.sample_task(jax.random.key(5))
    assert np.array_equal(a.start, b.start) and np.array_equal(a.goal, b.goal)


@pytest.mark.parametrize(
    ("start", "action"),
    [((0, 0), UP), ((0, 0), LEFT), ((4, 4), DOWN), ((4, 4), RIGHT), ((2, 3), STAY)],
)
def test_walls_and_stay_keep_the_agent_in_place(start, action):
    env = GridWorld(size=5)
    states, ts = rollout(env, task(start, (2, 0) if start != (2, 0) else (0, 1)), [action])
    assert states.position[0].tolist() == list(start)
    assert float(ts.reward[0]) == 0.0


def test_moves_go_where_their_names_say():
    env = GridWorld(size=5)
    states, _ = rollout(env, task((2, 2), (0, 0)), [UP, RIGHT, DOWN, DOWN, LEFT])
    assert states.position.tolist() == [[1, 2], [1, 3], [2, 3], [3, 3], [3, 2]]


def test_goal_pays_one_over_t_ends_the_episode_and_restarts_at_the_same_start():
    env = GridWorld(size=5, time_limit=10, episodes=3)
    states, ts = rollout(env, task((0, 0), (0, 3)), [STAY, RIGHT, RIGHT, RIGHT, DOWN])
    np.testing.assert_allclose(ts.reward, [0, 0, 0, 1 / 4, 0], rtol=1e-6)
    assert ts.episode_end.tolist() == [False, False, False, True, False]
    assert not ts.task_end.any()
    assert states.position[3].tolist() == [0, 0] and int(states.t[3]) == 0
    assert states.episode.tolist() == [0, 0, 0, 1, 1]
    assert ts.reward.dtype == jnp.float32


def test_time_limit_ends_each_episode_and_the_last_one_ends_the_task():
    env = GridWorld(size=5, time_limit=4, episodes=3)
    _, ts = rollout(env, task((0, 0), (4, 4)), [STAY] * env.horizon)
    assert ts.episode_end.tolist() == [False, False, False, True] * 3
    assert ts.task_end.tolist() == [False] * 11 + [True]
    assert float(ts.reward.sum()) == 0.0


@pytest.mark.parametrize(("kind", "size"), [("onehot", 10), ("image", 25)])
def test_observation_encodes_the_position(kind, size):
    env = GridWorld(size=5, observation=kind)
    assert env.observation_size == size
    _, first = env.reset(KEY, task((1, 3), (0, 0)))
    assert first.observation.shape == (size,) and first.observation.dtype == jnp.float32
    expected = np.zeros(size)
    expected[[1, 5 + 3] if kind == "onehot" else [1 * 5 + 3]] = 1
    np.testing.assert_array_equal(first.observation, expected)


def greedy_action(position, goal):
    """A shortest-path policy that knows the goal: fix the row, then the column."""
    row, col = goal - position
    action = jnp.select([row < 0, row > 0, col < 0, col > 0], [UP, DOWN, LEFT, RIGHT], STAY)
    return action.astype(jnp.int32)


def task_return(env, grid_task, policy_key):
    """Total reward of the greedy policy (policy_key=None) or of a uniform random one."""
    state, _ = env.reset(KEY, grid_task)

    def body(state, key):
        if policy_key is None:
            action = greedy_action(state.position, grid_task.goal)
        else:
            action = jax.random.randint(key, (), 0, NUM_ACTIONS)
        state, ts = env.step(key, state, action, grid_task)
        return state, ts.reward

    keys = jax.random.split(KEY if policy_key is None else policy_key, env.horizon)
    return jax.lax.scan(body, state, keys)[1].sum()


SHORT = GridWorld(size=5, time_limit=6, episodes=4)
greedy_returns = jax.jit(jax.vmap(lambda t: task_return(SHORT, t, None)))
random_returns = jax.jit(jax.vmap(lambda t, k: task_return(SHORT, t, k)))
oracle_returns = jax.jit(jax.vmap(SHORT.oracle_return))


@given(seed=st.integers(0, 2**31 - 1))
def test_oracle_return_is_what_a_shortest_path_policy_earns_and_random_earns_no_more(seed):
    tasks = sample_tasks(SHORT, jax.random.key(seed), 32)
    oracle = oracle_returns(tasks)
    np.testing.assert_allclose(greedy_returns(tasks), oracle, rtol=1e-6)
    random = random_returns(tasks, jax.random.split(jax.random.key(seed + 1), 32))
    assert (random <= oracle + 1e-6).all()
    distance = np.abs(np.asarray(tasks.goal) - np.asarray(tasks.start)).sum(axis=1)
    np.testing.assert_allclose(oracle, np.where(distance <= 6, 4 / distance, 0), rtol=1e-6)


def test_vmap_over_tasks_gives_independent_episodes():
    env = GridWorld()
    tasks = sample_tasks(env, KEY, 8)
    actions = jnp.arange(8, dtype=jnp.int32) % NUM_ACTIONS

    def first_step(grid_task, action):
        state, first = env.reset(KEY, grid_task)
        state, ts = env.step(KEY, state, action, grid_task)
        return first.observation, state.position, ts.reward

    batched = jax.jit(jax.vmap(first_step))(tasks, actions)
    assert batched[0].shape == (8, 10)
    one_at_a_time = jax.jit(first_step)
    for i in range(8):
        single = one_at_a_time(jax.tree.map(lambda a, i=i: a[i], tasks), actions[i])
        for got, want in zip(single, batched, strict=True):
            np.testing.assert_array_equal(got, want[i])


def test_after_the_task_ends_the_state_is_absorbing():
    env = GridWorld(size=5, time_limit=5, episodes=2)
    states, ts = rollout(env, task((0, 0), (0, 1)), [RIGHT] * 5)
    np.testing.assert_allclose(ts.reward, [1, 1, 0, 0, 0])
    assert ts.task_end.tolist() == [False, True, True, True, True]
    assert ts.episode_end.all() and states.position[-1].tolist() == [0, 0]


def test_shortest_path_is_the_manhattan_distance():
    assert int(shortest_path(task((0, 4), (3, 1)))) == 6
