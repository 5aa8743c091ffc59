"""An asynchronous laboratory around a continuous prior, for simulated campaigns.

The lab draws one task of the prior from its key. Each submitted experiment takes an
exponential duration (mean ``mean_duration``, in the caller's clock units), fails with
probability ``failure_rate`` (no result), and otherwise returns the task's value plus
``noise * N(0, 1)``. Results come back in completion order, so out of submission order.
Everything random about the i-th submission comes from ``fold_in(key, i)``: the same key
and the same submissions give the same results. The event queue is plain Python (it serves
service integration tests); ``sample_run`` is the pure, vmappable JAX part.
"""

from __future__ import annotations

import heapq
from collections.abc import Hashable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Run(NamedTuple):
    duration: jax.Array  # float32 > 0
    failed: jax.Array  # bool
    outcome: jax.Array  # float32, meaningless when failed


def sample_run(
    key: jax.Array, value: jax.Array, failure_rate: float, noise: float, mean_duration: float
) -> Run:
    """How one experiment with noise-free ``value`` turns out."""
    k_duration, k_fail, k_noise = jax.random.split(key, 3)
    return Run(
        duration=mean_duration * jax.random.exponential(k_duration),
        failed=jax.random.bernoulli(k_fail, failure_rate),
        outcome=value + noise * jax.random.normal(k_noise),
    )


class Lab:
    """``submit(experiment_id, x, now)``; ``poll(now)`` -> ``[(experiment_id, y or None)]``."""

    def __init__(
        self,
        prior: Any,
        key: jax.Array,
        failure_rate: float = 0.1,
        noise: float = 0.0,
        mean_duration: float = 1.0,
    ):
        task_key, self._key = jax.random.split(key)
        self.prior = prior
        self.task = prior.sample_task(task_key)
        self._run = jax.jit(
            lambda k, x: sample_run(
                k, prior.value(self.task, x), failure_rate, noise, mean_duration
            )
        )
        self._queue: list[tuple[float, int, Hashable, float | None]] = []
        self._submitted = 0

    @property
    def pending(self) -> int:
        """Experiments submitted whose result (or failure) has not been polled."""
        return len(self._queue)

    def optimum(self) -> tuple[np.ndarray, float]:
        """The task's best point and value, for regret."""
        x_star, y_star = self.prior.optimum(self.task)
        return np.asarray(x_star), float(y_star)

    def submit(self, experiment_id: Hashable, x: np.ndarray, now: float) -> float:
        """Start an experiment at point ``x`` [D]; returns when it will be done."""
        run = self._run(jax.random.fold_in(self._key, self._submitted), jnp.asarray(x, jnp.float32))
        done_at = now + float(run.duration)
        result = None if bool(run.failed) else float(run.outcome)
        heapq.heappush(self._queue, (done_at, self._submitted, experiment_id, result))
        self._submitted += 1
        return done_at

    def poll(self, now: float) -> list[tuple[Hashable, float | None]]:
        """Results of every experiment done by ``now``, earliest first; None = failed."""
        finished = []
        while self._queue and self._queue[0][0] <= now:
            _, _, experiment_id, result = heapq.heappop(self._queue)
            finished.append((experiment_id, result))
        return finished
