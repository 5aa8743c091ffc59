"""Acquisition functions on a ``GPPosterior`` and their multi-start optimiser in the box.

log-EI follows Ament et al. (2023), "Unexpected improvements to expected improvement":
EI = sigma * h(z) with h(z) = phi(z) + z Phi(z), and log h is evaluated in three regimes
(direct, via erfcx, asymptotic) so it stays finite and accurate far into the tail where the
naive EI underflows to zero and its gradient vanishes. We work in float32, so the asymptotic
branch (with its 1/z^4 correction, relative error ~ 100 / z^6) takes over at z = -30 where
the erfcx branch starts to lose digits to cancellation, rather than at -1/sqrt(eps).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp
import optax

from agents.baselines.gp_model import GPPosterior, predict

Kind = Literal["ei", "ucb"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_HALF_LOG_PI_OVER_2 = 0.5 * math.log(math.pi / 2.0)
_TAIL = -30.0


def _log1mexp(x: jax.Array) -> jax.Array:
    """log(1 - exp(x)) for x < 0, accurate on both sides of -log 2."""
    near = jnp.minimum(x, -1e-30)
    return jnp.where(
        x > -math.log(2.0), jnp.log(-jnp.expm1(near)), jnp.log1p(-jnp.exp(jnp.minimum(x, -0.5)))
    )


def log_h(z: jax.Array) -> jax.Array:
    """log(phi(z) + z Phi(z)); each branch sees a safe stand-in outside its own regime, so
    no NaN leaks into the gradient."""
    is_upper, is_tail = z > -1.0, z <= _TAIL
    upper = jnp.where(is_upper, z, 0.0)
    direct = jnp.log(jax.scipy.stats.norm.pdf(upper) + upper * jax.scipy.stats.norm.cdf(upper))
    middle_z = jnp.where(is_upper | is_tail, -2.0, z)
    middle = (
        -0.5 * middle_z**2
        - _HALF_LOG_2PI
        + _log1mexp(
            jnp.log(jax.scipy.special.erfcx(-middle_z / math.sqrt(2.0)) * -middle_z)
            + _HALF_LOG_PI_OVER_2
        )
    )
    tail_z = jnp.where(is_tail, z, _TAIL)
    inverse_square = 1.0 / tail_z**2
    tail = (
        -0.5 * tail_z**2
        - _HALF_LOG_2PI
        + jnp.log(inverse_square)
        + jnp.log1p(-3.0 * inverse_square + 15.0 * inverse_square**2)
    )
    return jnp.where(is_upper, direct, jnp.where(is_tail, tail, middle))


def log_expected_improvement(mean: jax.Array, std: jax.Array, best: jax.Array) -> jax.Array:
    return log_h((mean - best) / std) + jnp.log(std)


def acquisition(post: GPPosterior, x: jax.Array, kind: Kind, beta: float) -> jax.Array:
    """Acquisition values at ``x`` [Q, d]: log-EI over the best (fantasised) outcome so far,
    or UCB mean + sqrt(beta) std."""
    mean, var = predict(post, x)
    std = jnp.sqrt(var)
    if kind == "ucb":
        return mean + jnp.sqrt(beta) * std
    best = jnp.max(jnp.where(post.data.mask > 0, post.data.y, -jnp.inf))
    return log_expected_improvement(mean, std, best)


evaluate = jax.jit(acquisition, static_argnames=("kind",))


@partial(jax.jit, static_argnames=("kind", "raw_samples", "starts", "steps"))
def maximize(
    post: GPPosterior,
    incumbent: jax.Array,
    key: jax.Array,
    kind: Kind,
    beta: float = 2.0,
    raw_samples: int = 512,
    starts: int = 16,
    steps: int = 60,
) -> tuple[jax.Array, jax.Array]:
    """Multi-start projected Adam ascent in [0, 1]^d. Half the starts are the best of
    ``raw_samples`` uniform points, half the best of as many Gaussian perturbations of the
    incumbent; returns every start's end point [starts, d] and its value [starts]."""
    dim = post.data.x.shape[1]
    uniform_key, local_key = jax.random.split(key)
    uniform = jax.random.uniform(uniform_key, (raw_samples, dim))
    local = incumbent + 0.05 * jax.random.normal(local_key, (raw_samples, dim))
    local = jnp.clip(local, 0.0, 1.0)

    def best_of(points: jax.Array) -> jax.Array:
        _, index = jax.lax.top_k(acquisition(post, points, kind, beta), starts // 2)
        return points[index]

    x0 = jnp.concatenate([best_of(uniform), best_of(local)])
    optimiser = optax.adam(optax.cosine_decay_schedule(0.02, steps, alpha=0.05))

    def loss(x: jax.Array) -> jax.Array:
        return -jnp.sum(acquisition(post, x, kind, beta))

    def step(carry, _):
        x, state = carry
        updates, state = optimiser.update(jax.grad(loss)(x), state)
        return (jnp.clip(optax.apply_updates(x, updates), 0.0, 1.0), state), None

    (x, _), _ = jax.lax.scan(step, (x0, optimiser.init(x0)), length=steps)
    return x, acquisition(post, x, kind, beta)
