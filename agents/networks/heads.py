"""MLP embeddings, the diagonal-Gaussian belief head, and the distributions the heads output.

Distributions are plain arrays plus pure functions (no distribution objects), so they pass
through ``jit``/``vmap``/``lax.scan`` and into the planner unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_HALF_LOG_2PI = 0.5 * np.log(2.0 * np.pi)


class MLP(nn.Module):
    """Dense layers, each followed by leaky-ReLU and LayerNorm (source App. 4.C.4)."""

    widths: Sequence[int] = (128, 64, 32)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.widths:
            x = nn.LayerNorm()(nn.leaky_relu(nn.Dense(width)(x)))
        return x


class Gaussian(NamedTuple):
    """Diagonal Gaussian over the last axis."""

    mean: jax.Array
    log_std: jax.Array


class GaussianHead(nn.Module):
    """MLP torso, then a linear map to the mean and (bounded) log-std of ``size`` dims."""

    size: int
    widths: Sequence[int] = (128, 64, 32)

    @nn.compact
    def __call__(self, x: jax.Array) -> Gaussian:
        x = MLP(self.widths)(x)
        mean = nn.Dense(self.size)(x)
        log_std = jnp.clip(nn.Dense(self.size)(x), LOG_STD_MIN, LOG_STD_MAX)
        return Gaussian(mean, log_std)


class ScalarHead(nn.Module):
    widths: Sequence[int] = (128, 64, 32)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.Dense(1)(MLP(self.widths)(x))[..., 0]


def gaussian_log_prob(dist: Gaussian, x: jax.Array) -> jax.Array:
    """Per-dimension log-density [..., d]."""
    z = (x - dist.mean) * jnp.exp(-dist.log_std)
    return -0.5 * z**2 - dist.log_std - _HALF_LOG_2PI


def gaussian_sample(key: jax.Array, dist: Gaussian) -> jax.Array:
    return dist.mean + jnp.exp(dist.log_std) * jax.random.normal(key, dist.mean.shape)


def gaussian_entropy(dist: Gaussian) -> jax.Array:
    return jnp.sum(dist.log_std + 0.5 + _HALF_LOG_2PI, axis=-1)


def gaussian_kl(p: Gaussian, q: Gaussian) -> jax.Array:
    """KL(p || q) of diagonal Gaussians, summed over the last axis."""
    var_ratio = jnp.exp(2.0 * (p.log_std - q.log_std))
    mahalanobis = ((p.mean - q.mean) * jnp.exp(-q.log_std)) ** 2
    return 0.5 * jnp.sum(var_ratio + mahalanobis - 1.0 - 2.0 * (p.log_std - q.log_std), axis=-1)


# --- tanh-Gaussian over a masked box, reported in the unit cube [0, 1]^d ---------------------

_EDGE = 1e-6


def box_sample(key: jax.Array, dist: Gaussian) -> jax.Array:
    """A point of [0, 1]^d: u = (tanh(z) + 1) / 2 with z ~ N(mean, std)."""
    return 0.5 * (jnp.tanh(gaussian_sample(key, dist)) + 1.0)


def box_log_prob(dist: Gaussian, u: jax.Array, mask: jax.Array) -> jax.Array:
    """Log-density of unit-cube points ``u`` [..., d] over the dims where ``mask`` is 1."""
    y = jnp.clip(2.0 * u - 1.0, -1.0 + _EDGE, 1.0 - _EDGE)
    z = jnp.arctanh(y)
    # density of u: N(z) / |du/dz|, du/dz = (1 - tanh^2 z) / 2
    per_dim = gaussian_log_prob(dist, z) - jnp.log(0.5 * (1.0 - y**2))
    return jnp.sum(per_dim * mask, axis=-1)


def box_mode(dist: Gaussian) -> jax.Array:
    return 0.5 * (jnp.tanh(dist.mean) + 1.0)


# --- categorical over the first k of k_max choices ------------------------------------------


def masked_logits(logits: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.where(mask > 0, logits, -1e9)


def categorical_log_prob(logits: jax.Array, mask: jax.Array, one_hot: jax.Array) -> jax.Array:
    return jnp.sum(jax.nn.log_softmax(masked_logits(logits, mask)) * one_hot, axis=-1)
