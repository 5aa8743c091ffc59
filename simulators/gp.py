"""The ``gp`` prior: functions drawn from a Gaussian-process prior on ``[0, 1]^D``.

A task is a random-Fourier-feature sample (Rahimi & Recht 2007) of a zero-mean GP with unit
signal variance, so it is a fixed finite parameter vector and ``value`` is consistent at
any point: ``f(x) = sqrt(2 / M) sum_m w_m cos(omega_m . x + b_m)``, ``w ~ N(0, 1)``,
``b ~ U[0, 2 pi]``. The frequencies come from the kernel's spectral density with one
length-scale per dimension, log-uniform in ``lengthscales``: Gaussian ``omega ~ N(0, 1/l^2)``
for RBF, multivariate Student-t with 5 degrees of freedom for Matern-5/2.

``optimum`` is approximate, by a documented dense search: the best of ``search_points``
scrambled Sobol points, then ``ascent_steps`` projected gradient-ascent steps from the
``starts`` best of them (step ``0.1 l_min^2``, below the inverse curvature ``~l^2``).

Each interaction is one step: action = ``x`` [D], reward = ``f(x)``, observation =
``f(x) + noise_std * N(0, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import qmc

from simulators import _stateless
from simulators.base import TimeStep

Kernel = Literal["rbf", "matern52"]
_MATERN_DOF = 5.0  # Student-t degrees of freedom 2 nu of the Matern-5/2 spectral density


class GPTask(NamedTuple):
    frequency: jax.Array  # [M, D] omega
    bias: jax.Array  # [M]
    weight: jax.Array  # [M]
    lengthscale: jax.Array  # [D]


def value(task: GPTask, x: jax.Array) -> jax.Array:
    """Noise-free ``f(x)`` for one point x [D] (vmap over points or tasks)."""
    features = jnp.cos(task.frequency @ x + task.bias)
    return jnp.sqrt(2.0 / task.weight.shape[0]) * jnp.dot(task.weight, features)


@dataclass(frozen=True)
class GaussianProcess:
    """Static settings of the prior; see the module docstring."""

    dims: int = 2
    horizon: int = 20
    kernel: Kernel = "rbf"
    features: int = 256
    lengthscales: tuple[float, float] = (0.1, 0.5)
    noise_std: float = 0.0
    search_points: int = 4096
    starts: int = 8
    ascent_steps: int = 100

    def sample_task(self, key: jax.Array) -> GPTask:
        k_len, k_dir, k_chi, k_bias, k_weight = jax.random.split(key, 5)
        low, high = np.log(self.lengthscales)
        lengthscale = jnp.exp(jax.random.uniform(k_len, (self.dims,), minval=low, maxval=high))
        direction = jax.random.normal(k_dir, (self.features, self.dims))
        if self.kernel == "matern52":
            chi2 = 2.0 * jax.random.gamma(k_chi, _MATERN_DOF / 2, (self.features, 1))
            direction = direction * jnp.sqrt(_MATERN_DOF / chi2)
        return GPTask(
            frequency=direction / lengthscale,
            bias=jax.random.uniform(k_bias, (self.features,), maxval=2 * jnp.pi),
            weight=jax.random.normal(k_weight, (self.features,)),
            lengthscale=lengthscale,
        )

    def optimum(self, task: GPTask) -> tuple[jax.Array, jax.Array]:
        """``(x_star [D], f_star)`` by the dense search of the module docstring."""
        sobol = qmc.Sobol(self.dims, scramble=True, seed=0).random(self.search_points)
        points = jnp.asarray(sobol, jnp.float32)
        on_points = jax.vmap(value, (None, 0))(task, points)
        starts = points[jax.lax.top_k(on_points, self.starts)[1]]
        rate = 0.1 * jnp.min(task.lengthscale) ** 2
        gradient = jax.vmap(jax.grad(value, argnums=1), (None, 0))

        def ascend(x, _):
            return jnp.clip(x + rate * gradient(task, x), 0.0, 1.0), None

        ends, _ = jax.lax.scan(ascend, starts, None, length=self.ascent_steps)
        on_ends = jax.vmap(value, (None, 0))(task, ends)
        best = jnp.argmax(on_ends)
        return ends[best], on_ends[best]

    def reset(self, key: jax.Array, task: GPTask) -> tuple[_stateless.StepCount, TimeStep]:
        return _stateless.reset()

    def step(
        self, key: jax.Array, state: _stateless.StepCount, action: jax.Array, task: GPTask
    ) -> tuple[_stateless.StepCount, TimeStep]:
        reward = value(task, action)
        outcome = reward + self.noise_std * jax.random.normal(key)
        return _stateless.step(state, outcome, reward, self.horizon)

    value = staticmethod(value)
