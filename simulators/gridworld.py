"""The ``gridworld`` prior: find a hidden goal in an n x n open grid (dissertation App.
4.C.1, after Zintgraf et al. 2021; App. 2.B.4 describes the same grid).

A task is a start tile and a goal tile, uniform and distinct. Actions are 0 up (row - 1),
1 down, 2 left (column - 1), 3 right, 4 stay; a move into a wall leaves the agent in place.
The reward is ``1 / t`` on reaching the goal at step ``t`` of the episode (t = 1, 2, ...)
and 0 elsewhere. An episode ends on the goal or after ``time_limit`` steps, and the agent
is put back on the *same* start tile; the task (goal fixed, belief kept) ends after
``episodes`` episodes, so ``horizon = episodes * time_limit`` steps at most. Defaults follow
App. 4.C.1: 5 x 5 (the grid of Ch. 2), 10 steps, 6 episodes.

The observation is the agent position, with ``observation="onehot"`` (default, App. 2.B.4)
the row one-hot followed by the column one-hot [2n], with ``"image"`` (App. 4.C.1) the
flattened n x n image with a 1 on the agent [n*n]. Like gymnax, a step that ends an
episode already returns the state (and observation) of the next episode's start. Once the
task has ended the state is absorbing (no reward, both flags set), so a fixed-length scan
of ``horizon`` steps is a whole task however fast the goal is found.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from simulators.base import TimeStep

MOVES = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], jnp.int32)
NUM_ACTIONS = 5


class GridTask(NamedTuple):
    start: jax.Array  # [2] int32 (row, column)
    goal: jax.Array  # [2] int32, never equal to start


class GridState(NamedTuple):
    position: jax.Array  # [2] int32
    t: jax.Array  # int32 steps taken in this episode
    episode: jax.Array  # int32 episodes finished in this task


def shortest_path(task: GridTask) -> jax.Array:
    """Steps from start to goal on an open grid: the Manhattan distance (>= 1)."""
    return jnp.sum(jnp.abs(task.goal - task.start))


@dataclass(frozen=True)
class GridWorld:
    """Static settings of the prior; see the module docstring."""

    size: int = 5
    time_limit: int = 10
    episodes: int = 6
    observation: Literal["onehot", "image"] = "onehot"

    @property
    def horizon(self) -> int:
        return self.episodes * self.time_limit

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    @property
    def observation_size(self) -> int:
        return 2 * self.size if self.observation == "onehot" else self.size * self.size

    @property
    def first_episode_success_bound(self) -> float:
        """The most often any policy can find the goal in episode 1: each step lands on at
        most one tile not seen yet, and the goal is uniform over the other tiles."""
        other_tiles = self.size * self.size - 1
        return min(self.time_limit, other_tiles) / other_tiles

    def oracle_return(self, task: GridTask) -> jax.Array:
        """Task return of an agent that knows the goal: the shortest path every episode."""
        steps = shortest_path(task)
        per_episode = jnp.where(steps <= self.time_limit, 1.0 / steps, 0.0)
        return (self.episodes * per_episode).astype(jnp.float32)

    def sample_task(self, key: jax.Array) -> GridTask:
        k_start, k_goal = jax.random.split(key)
        tiles = self.size * self.size
        start = jax.random.randint(k_start, (), 0, tiles)
        goal = (start + jax.random.randint(k_goal, (), 1, tiles)) % tiles  # any other tile
        as_cell = lambda i: jnp.stack([i // self.size, i % self.size]).astype(jnp.int32)
        return GridTask(as_cell(start), as_cell(goal))

    def _observe(self, position: jax.Array) -> jax.Array:
        if self.observation == "onehot":
            return jax.nn.one_hot(position, self.size, dtype=jnp.float32).reshape(-1)
        tile = position[0] * self.size + position[1]
        return jax.nn.one_hot(tile, self.size**2, dtype=jnp.float32)

    def reset(self, key: jax.Array, task: GridTask) -> tuple[GridState, TimeStep]:
        zero = jnp.array(0, jnp.int32)
        no = jnp.array(False)
        state = GridState(task.start, zero, zero)
        return state, TimeStep(self._observe(task.start), jnp.array(0.0, jnp.float32), no, no)

    def step(
        self, key: jax.Array, state: GridState, action: jax.Array, task: GridTask
    ) -> tuple[GridState, TimeStep]:
        position = jnp.clip(state.position + MOVES[action], 0, self.size - 1)
        t = state.t + 1
        at_goal = jnp.all(position == task.goal)
        finished = state.episode >= self.episodes  # the task is over: absorb
        episode_end = at_goal | (t >= self.time_limit) | finished
        task_end = episode_end & (state.episode + 1 >= self.episodes)
        next_state = jax.tree.map(
            lambda *options: jnp.select([finished, episode_end], options[:2], options[2]),
            state,
            GridState(task.start, jnp.zeros_like(t), state.episode + 1),
            GridState(position, t, state.episode),
        )
        reward = jnp.where(at_goal & ~finished, 1.0 / t, 0.0).astype(jnp.float32)
        return next_state, TimeStep(
            self._observe(next_state.position), reward, episode_end, task_end
        )
