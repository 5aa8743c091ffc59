"""TRT-SMC with the true gridworld model: reaching the goal, and revived resampling."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from agents.planning.model import environment_model
from agents.planning.smc import action_probs, bootstrap_config, run_smc, smc_policy, trt_config
from simulators.gridworld import NUM_ACTIONS, GridTask, GridWorld

GRID = GridWorld(size=5, time_limit=16, episodes=1)
MODEL = environment_model(GRID, NUM_ACTIONS)


def grid_tasks(num: int, key: jax.Array) -> GridTask:
    return jax.vmap(GRID.sample_task)(jax.random.split(key, num))


@functools.partial(jax.jit, static_argnames="config")
def episode_success(key: jax.Array, task: GridTask, config) -> jax.Array:
    """Act greedily on the planner's root policy every step; did the agent reach the goal
    within the time limit?"""
    state, _ = GRID.reset(key, task)

    def act(carry, step_key):
        state, reached, over = carry
        out = run_smc(task, step_key, state, model=MODEL, config=config)
        action = jnp.argmax(action_probs(out.root_actions, out.root_probs, NUM_ACTIONS))
        state, timestep = GRID.step(step_key, state, action, task)
        reached = reached | (~over & (timestep.reward > 0))
        return (state, reached, over | timestep.episode_end), None

    carry = (state, jnp.bool_(False), jnp.bool_(False))
    (_, reached, _), _ = jax.lax.scan(act, carry, jax.random.split(key, GRID.time_limit))
    return reached


def test_trt_smc_reaches_the_goal_and_reports_the_baseline():
    num = 48
    tasks = grid_tasks(num, jax.random.key(0))
    keys = jax.random.split(jax.random.key(1), num)
    rates = {}
    for name, config in {
        "trt-smc": trt_config(16, 8, temperature=0.02, greediness=0.3),
        "smc": bootstrap_config(16, 8, temperature=0.02),
    }.items():
        rates[name] = float(jax.vmap(episode_success, (0, 0, None))(keys, tasks, config).mean())
    print(f"gridworld 5x5, K=16, m=8, uniform prior, true model: success {rates}")
    # Every goal is within 8 moves of its start, so depth 8 allows all of them.
    assert rates["trt-smc"] >= 0.85


def test_revived_resampling_never_keeps_a_terminal_particle():
    # The goal next to the start: many particles end their episode in the first steps, and
    # the reward they collect makes plain resampling copy them.
    task = GridTask(jnp.array([2, 2], jnp.int32), jnp.array([2, 3], jnp.int32))
    state, _ = GRID.reset(jax.random.key(0), task)
    roots = jax.tree.map(lambda x: jnp.broadcast_to(x, (64,) + x.shape), state)
    fractions = {}
    for revived in (True, False):
        config = bootstrap_config(16, 6, revived=revived, message_passing=True)
        out = smc_policy(task, jax.random.key(2), roots, model=MODEL, config=config)
        fractions[revived] = np.asarray(out.terminal_fraction)
    print(f"terminal fraction after resampling, revived: {fractions[True].mean(0)}")
    print(f"terminal fraction after resampling, plain:   {fractions[False].mean(0)}")
    assert np.all(fractions[True] == 0.0)
    assert fractions[False].mean() > 0.2
