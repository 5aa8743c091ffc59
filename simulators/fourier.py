"""The ``fourier`` prior: D-dimensional function optimisation (dissertation App. 4.C.1).

``r(x) = mean_i f_i(x_i)`` on ``[0, 1]^D`` with, per dimension,
``f_i(x) = a_0 + sum_{k=1,2} a_k cos(2 pi k (x - c_k) - phi_k)``,
``a ~ U[0.1, 1.1]``, ``phi, c ~ U[0, pi]`` independent per term and dimension. The printed
formula of the dissertation has no harmonic factor ``k`` (its two terms then share one
frequency); ``harmonic=False`` reproduces it.

A task stores each cosine as ``cos(2 pi (k x - theta_k))`` with the phase folded into
``theta_k = (k c_k + phi_k / 2 pi) mod 1`` (in turns). This is the same function, but it
keeps every float32 angle below ``pi`` in magnitude, so values are accurate to ~1e-7
instead of the ~1e-6 lost when ``2 pi k (x - c)`` reaches 40 radians.

Each interaction is one step: action = the point ``x`` [D], observation = reward = ``r(x)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from simulators import _stateless
from simulators.base import TimeStep

_TWO_PI = 2.0 * jnp.pi
_GRID = 4097  # points of the 1-D grid search: spacing 2.4e-4, well inside one peak
_NEWTON_STEPS = 4


class FourierTask(NamedTuple):
    offset: jax.Array  # [D] a_0
    amplitude: jax.Array  # [D, 2] a_1, a_2
    phase: jax.Array  # [D, 2] theta_k in turns, in [0, 1)
    frequency: jax.Array  # [2] (1, 2) true harmonics, (1, 1) the printed form


def _wave(task: FourierTask, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Angles [D, 2] in [-pi, pi] and their frequencies in radians, for x [D]."""
    turns = task.frequency * x[:, None] - task.phase
    turns = turns - jnp.round(turns)  # exact in float32: keeps the angle small
    return _TWO_PI * turns, _TWO_PI * task.frequency


def components(task: FourierTask, x: jax.Array) -> jax.Array:
    """The per-dimension values ``f_i(x_i)`` [D]."""
    angle, _ = _wave(task, x)
    return task.offset + jnp.sum(task.amplitude * jnp.cos(angle), axis=-1)


def value(task: FourierTask, x: jax.Array) -> jax.Array:
    """Noise-free ``r(x)`` for one point x [D] (vmap over points or tasks)."""
    return jnp.mean(components(task, x))


def optimum(task: FourierTask) -> tuple[jax.Array, jax.Array]:
    """``(x_star [D], r_star)``: the exact maximiser, found per dimension (r is separable)
    by a dense grid search and Newton steps on ``f_i'`` kept inside the winning grid cell."""
    grid = jnp.linspace(0.0, 1.0, _GRID, dtype=jnp.float32)
    on_grid = jax.vmap(lambda g: components(task, jnp.full_like(task.offset, g)))(grid)
    best = grid[jnp.argmax(on_grid, axis=0)]  # [D]
    cell = 1.0 / (_GRID - 1)
    low, high = jnp.maximum(best - cell, 0.0), jnp.minimum(best + cell, 1.0)

    def newton(x, _):
        angle, omega = _wave(task, x)
        slope = -jnp.sum(task.amplitude * omega * jnp.sin(angle), axis=-1)
        curvature = -jnp.sum(task.amplitude * omega**2 * jnp.cos(angle), axis=-1)
        moved = jnp.clip(x - slope / jnp.where(curvature < 0, curvature, -1.0), low, high)
        return jnp.where(curvature < 0, moved, x), None

    refined, _ = jax.lax.scan(newton, best, None, length=_NEWTON_STEPS)
    keep = components(task, refined) >= components(task, best)
    x_star = jnp.where(keep, refined, best)
    return x_star, value(task, x_star)


@dataclass(frozen=True)
class Fourier:
    """Static settings of the prior; see the module docstring."""

    dims: int = 2
    horizon: int = 20
    harmonic: bool = True

    def sample_task(self, key: jax.Array) -> FourierTask:
        k_amp, k_phi, k_shift = jax.random.split(key, 3)
        amplitude = jax.random.uniform(k_amp, (self.dims, 3), minval=0.1, maxval=1.1)
        phi = jax.random.uniform(k_phi, (self.dims, 2), maxval=jnp.pi)
        shift = jax.random.uniform(k_shift, (self.dims, 2), maxval=jnp.pi)
        frequency = jnp.array([1.0, 2.0] if self.harmonic else [1.0, 1.0], jnp.float32)
        phase = jnp.mod(frequency * shift + phi / _TWO_PI, 1.0)
        return FourierTask(amplitude[:, 0], amplitude[:, 1:], phase, frequency)

    def reset(self, key: jax.Array, task: FourierTask) -> tuple[_stateless.StepCount, TimeStep]:
        return _stateless.reset()

    def step(
        self, key: jax.Array, state: _stateless.StepCount, action: jax.Array, task: FourierTask
    ) -> tuple[_stateless.StepCount, TimeStep]:
        reward = value(task, action)
        return _stateless.step(state, reward, reward, self.horizon)

    value = staticmethod(value)
    optimum = staticmethod(optimum)
