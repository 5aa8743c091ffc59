"""Finite candidate pools: pool campaigns choose among fixed candidates, not a box.

``Pool(base, size)`` turns a continuous prior (``fourier``, ``gp``) into a pool prior: a
task is ``size`` candidates uniform in ``[0, 1]^D`` with their noise-free values under one
task of ``base``. ``Pool.from_csv(path)`` loads a fixed pool from a table (columns = the
parameters, then one outcome column): every "sampled" task is that table, its parameters
min-max scaled into the agent frame ``[0, 1]^D``. Action = candidate index (int32); reward =
observation = that candidate's value; each pick is one step of a ``horizon``-step task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from simulators import _stateless
from simulators.base import TimeStep


class PoolTask(NamedTuple):
    candidates: jax.Array  # [N, D] float32 in [0, 1]
    values: jax.Array  # [N] float32 noise-free outcome of each candidate


def optimum(task: PoolTask) -> tuple[jax.Array, jax.Array]:
    """``(best index, best value)`` of the pool."""
    best = jnp.argmax(task.values)
    return best, task.values[best]


@dataclass(frozen=True, eq=False)
class Pool:
    """A pool prior: over tasks of ``base`` or, with ``table``, one fixed pool."""

    base: Any = None  # a continuous prior with ``dims``, ``sample_task`` and ``value``
    size: int = 256
    horizon: int = 20
    table: PoolTask | None = None
    names: tuple[str, ...] = field(default=())  # parameter names of a CSV pool

    @classmethod
    def from_csv(cls, path: str | Path, outcome: str | None = None, horizon: int = 20) -> Pool:
        """Load a pool; ``outcome`` names the outcome column (default: the last one)."""
        data = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64)
        columns = list(data.dtype.names)
        outcome = columns[-1] if outcome is None else outcome
        if outcome not in columns:
            raise ValueError(f"{path}: no outcome column {outcome!r}; columns are {columns}")
        names = tuple(c for c in columns if c != outcome)
        raw = np.column_stack([np.atleast_1d(data[c]) for c in names])
        if not np.all(np.isfinite(raw)) or not np.all(np.isfinite(data[outcome])):
            raise ValueError(f"{path}: every cell must be a finite number")
        low, span = raw.min(axis=0), np.ptp(raw, axis=0)
        scaled = (raw - low) / np.where(span > 0, span, 1.0)  # a constant column maps to 0
        table = PoolTask(
            jnp.asarray(scaled, jnp.float32), jnp.asarray(np.atleast_1d(data[outcome]), jnp.float32)
        )
        return cls(size=len(scaled), horizon=horizon, table=table, names=names)

    @property
    def dims(self) -> int:
        return self.table.candidates.shape[1] if self.table is not None else self.base.dims

    @property
    def num_actions(self) -> int:
        return self.size

    def sample_task(self, key: jax.Array) -> PoolTask:
        if self.table is not None:
            return self.table
        k_task, k_points = jax.random.split(key)
        base_task = self.base.sample_task(k_task)
        candidates = jax.random.uniform(k_points, (self.size, self.base.dims))
        return PoolTask(candidates, jax.vmap(self.base.value, (None, 0))(base_task, candidates))

    def reset(self, key: jax.Array, task: PoolTask) -> tuple[_stateless.StepCount, TimeStep]:
        return _stateless.reset()

    def step(
        self, key: jax.Array, state: _stateless.StepCount, action: jax.Array, task: PoolTask
    ) -> tuple[_stateless.StepCount, TimeStep]:
        reward = task.values[action]
        return _stateless.step(state, reward, reward, self.horizon)

    optimum = staticmethod(optimum)
