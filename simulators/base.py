"""The one interface every task prior implements.

A prior is a small frozen dataclass of static settings (shapes, horizons) with pure
functions over pytrees: the task parameters are separate from the state, so a batch of
tasks is just ``jax.vmap`` over keys, and every function takes an explicit PRNG key.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax

PyTree = Any


class TimeStep(NamedTuple):
    """What one call to ``reset`` or ``step`` returns besides the new state."""

    observation: jax.Array
    reward: jax.Array  # scalar float32
    episode_end: jax.Array  # scalar bool: this episode is over (gridworld: goal or time limit)
    task_end: jax.Array  # scalar bool: the task is over; a new task (and belief) follows


class Environment(Protocol):
    """``sample_task(key) -> task``; ``reset(key, task) -> (state, timestep)``;
    ``step(key, state, action, task) -> (state, timestep)``."""

    horizon: int

    def sample_task(self, key: jax.Array) -> PyTree: ...

    def reset(self, key: jax.Array, task: PyTree) -> tuple[PyTree, TimeStep]: ...

    def step(
        self, key: jax.Array, state: PyTree, action: jax.Array, task: PyTree
    ) -> tuple[PyTree, TimeStep]: ...
