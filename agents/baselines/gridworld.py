"""Reference policies for the gridworld, with the ``Policy`` interface of
``agents.training.gridworld`` (``policy(carry, inputs, key) -> (carry, decision)``).

- ``explorer``: the exact belief (the goal is uniform over the tiles not yet visited, start
  excluded) with a greedy plan: walk to the nearest unvisited tile until a reward shows where
  the goal is, then take the shortest path to it every episode. Not Bayes-optimal (greedy
  nearest-tile sweeps are not the shortest covering walks), but close to it on an open grid,
  so it says what a well-trained agent can reach under the simulator's time limit.
- ``random_moves``: uniform moves.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from agents.training.gridworld import Decision
from simulators.gridworld import NUM_ACTIONS


class ExplorerCarry(NamedTuple):
    visited: jax.Array  # [n, n] bool
    goal_known: jax.Array  # bool
    goal: jax.Array  # [2] int32


def explorer_carry(size: int) -> ExplorerCarry:
    return ExplorerCarry(
        jnp.zeros((size, size), bool), jnp.array(False), jnp.zeros((2,), jnp.int32)
    )


def _step_towards(position: jax.Array, target: jax.Array) -> jax.Array:
    """The move (0 up, 1 down, 2 left, 3 right, 4 stay) that shortens the Manhattan distance,
    rows first."""
    d_row, d_col = target[0] - position[0], target[1] - position[1]
    return jnp.select([d_row < 0, d_row > 0, d_col < 0, d_col > 0], [0, 1, 2, 3], 4).astype(
        jnp.int32
    )


def explorer(carry: ExplorerCarry, seen, key):
    found = seen.prev_reward > 0
    goal_known = carry.goal_known | found
    goal = jnp.where(found & ~carry.goal_known, seen.arrived, carry.goal)
    visited = carry.visited.at[tuple(seen.position)].set(True).at[tuple(seen.arrived)].set(True)
    size = visited.shape[0]
    rows, cols = jnp.meshgrid(jnp.arange(size), jnp.arange(size), indexing="ij")
    distance = jnp.abs(rows - seen.position[0]) + jnp.abs(cols - seen.position[1])
    nearest = jnp.argmin(jnp.where(visited, 10 * size, distance).reshape(-1))
    target = jnp.where(goal_known, goal, jnp.stack([nearest // size, nearest % size]))
    action = _step_towards(seen.position, target)
    zero = jnp.array(0.0, jnp.float32)
    return ExplorerCarry(visited, goal_known, goal), Decision(action, zero, zero)


def random_moves(carry, seen, key):
    action = jax.random.randint(key, (), 0, NUM_ACTIONS - 1)  # the four moves, never "stay"
    zero = jnp.array(0.0, jnp.float32)
    return carry, Decision(action.astype(jnp.int32), zero, zero)
