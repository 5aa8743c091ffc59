"""The ``bandit`` prior: k-armed Bernoulli bandits (dissertation App. 2.B.4).

A task is the vector of arm success probabilities, drawn either independently per arm from
``Beta(a, b)`` (``prior="beta"``, default ``Beta(1, 1)``) or jointly from a symmetric
``Dirichlet(alpha)`` (``prior="dirichlet"``, default 0.2 as in training; 0.3 was the test
prior). Action = arm index (int32); reward = observation = a Bernoulli draw of that arm.
Every pull is its own episode (the dissertation's discount 0); the task ends after
``horizon`` pulls (50 in App. 2.B.4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from simulators import _stateless
from simulators.base import TimeStep


class BanditTask(NamedTuple):
    probability: jax.Array  # [k] success probability of each arm


def arm_means(task: BanditTask) -> jax.Array:
    """Expected reward of each arm [k]."""
    return task.probability


def best_arm_value(task: BanditTask) -> jax.Array:
    """Expected reward of the best arm: the benchmark of regret."""
    return jnp.max(task.probability)


@dataclass(frozen=True)
class Bandit:
    """Static settings of the prior; see the module docstring."""

    arms: int = 5
    horizon: int = 50
    prior: Literal["beta", "dirichlet"] = "beta"
    a: float = 1.0
    b: float = 1.0
    alpha: float = 0.2

    @property
    def num_actions(self) -> int:
        return self.arms

    def sample_task(self, key: jax.Array) -> BanditTask:
        if self.prior == "beta":
            return BanditTask(jax.random.beta(key, self.a, self.b, (self.arms,)))
        return BanditTask(jax.random.dirichlet(key, jnp.full((self.arms,), self.alpha)))

    def reset(self, key: jax.Array, task: BanditTask) -> tuple[_stateless.StepCount, TimeStep]:
        return _stateless.reset()

    def step(
        self, key: jax.Array, state: _stateless.StepCount, action: jax.Array, task: BanditTask
    ) -> tuple[_stateless.StepCount, TimeStep]:
        success = jax.random.bernoulli(key, task.probability[action]).astype(jnp.float32)
        return _stateless.step(state, success, success, self.horizon)

    arm_means = staticmethod(arm_means)
    best_arm_value = staticmethod(best_arm_value)
