"""Bookkeeping shared by the stateless priors (fourier, gp, bandit, pool).

These tasks have no dynamics: every interaction is its own one-step episode (as the
bandit of App. 2.B.4 and the function optimisation of App. 4.C.1), while the belief is
kept over the whole task, which ends after ``horizon`` interactions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from simulators.base import TimeStep


class StepCount(NamedTuple):
    """The only state a stateless prior has: interactions made in this task."""

    t: jax.Array  # int32 scalar


def reset() -> tuple[StepCount, TimeStep]:
    """Nothing observed yet: a zero outcome, no reward, no flags."""
    no = jnp.array(False)
    return StepCount(jnp.array(0, jnp.int32)), TimeStep(
        jnp.zeros((1,), jnp.float32), jnp.array(0.0, jnp.float32), no, no
    )


def step(
    state: StepCount, outcome: jax.Array, reward: jax.Array, horizon: int
) -> tuple[StepCount, TimeStep]:
    """One interaction: observe ``outcome``, earn ``reward``, end the task at ``horizon``."""
    t = state.t + 1
    timestep = TimeStep(
        observation=jnp.reshape(outcome, (1,)).astype(jnp.float32),
        reward=jnp.asarray(reward, jnp.float32),
        episode_end=jnp.array(True),
        task_end=t >= horizon,
    )
    return StepCount(t), timestep
