"""Laplace VRNN: a post-hoc Gaussian belief for a point-estimate recurrent agent (source Ch. 2).

A recurrent agent carries a state ``phi`` and reads a feature vector ``z = f(phi, x)`` off one
step of its cell on input ``x``. Treating every past input as an independent Gaussian
likelihood around ``f(x_i; phi)`` with an uninformative prior (source Prop. 2.3, Eq. 2.9)
gives the belief ``N(z_t, Lambda_t^{-1})`` with

    Lambda_t = sum_i J_i J_i^T,   J_i = d f(x_i; phi) / d phi at phi = phi_t   ([m, n]),

computed with whichever automatic-differentiation mode needs fewer passes per input:
forward mode (``jax.jacfwd``, n JVPs) when the state is no larger than the features, else
reverse mode (``jax.jacrev``, m VJPs; the ``rl2`` agent's S5 state has n = 256, m = 32).
Two factorisations of the source (App. 2.A.2) are offered:

- ``stationary``: the last ``window`` inputs re-linearised at the current ``phi_t`` plus a
  small isotropic ``damping``: ``Lambda_t = damping I + sum_{i in window} J_i J_i^T``;
- ``markov`` ("sum Sigma"): the previous precision plus the newest window's terms,
  ``Lambda_t = Lambda_{t-1} + sum_{i in window} J_i J_i^T`` from ``Lambda_0 = prior I``
  (window 1 is the source's fastest and best-behaved variant).

Only the precision is accumulated, never the mean (the source's Sigma-only ablation): the
base network is left untouched, so the belief can be bolted onto any trained checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

Readout = Callable[[jax.Array, jax.Array], jax.Array]  # (phi [n], x [d]) -> z [m]
Variant = Literal["stationary", "markov"]

_JITTER = 1e-6  # keeps the Cholesky factor finite when Lambda is rank deficient


class GaussianBelief(NamedTuple):
    mean: jax.Array  # [m]
    precision: jax.Array  # [m, m], symmetric positive definite


class LaplaceState(NamedTuple):
    inputs: jax.Array  # [window, d] ring buffer of the most recent inputs
    count: jax.Array  # int32: inputs seen so far
    precision: jax.Array  # [m, m] Lambda_t


def init(window: int, input_dim: int, features: int, prior_precision: float) -> LaplaceState:
    """Nothing seen yet: an isotropic prior precision."""
    return LaplaceState(
        inputs=jnp.zeros((window, input_dim)),
        count=jnp.array(0, jnp.int32),
        precision=prior_precision * jnp.eye(features),
    )


def jacobians(readout: Readout, phi: jax.Array, inputs: jax.Array) -> jax.Array:
    """``d f(x_i; phi) / d phi`` at ``phi`` for every row of ``inputs`` [k, d] -> [k, m, n]."""
    features = jax.eval_shape(readout, phi, inputs[0]).shape[0]
    jacobian = jax.jacfwd if phi.shape[0] <= features else jax.jacrev
    return jax.vmap(jacobian(readout), in_axes=(None, 0))(phi, inputs)


def outer_sum(jac: jax.Array, mask: jax.Array) -> jax.Array:
    """``sum_i mask_i J_i J_i^T`` for ``jac`` [k, m, n] and ``mask`` [k] -> [m, m]."""
    return jnp.einsum("kmn,kpn,k->mp", jac, jac, mask.astype(jac.dtype))


def update(
    readout: Readout,
    state: LaplaceState,
    phi: jax.Array,
    x: jax.Array,
    variant: Variant,
    damping: float = 1e-3,
) -> LaplaceState:
    """Absorb input ``x`` [d] whose step produced state ``phi`` [n] (= phi_t)."""
    window = state.inputs.shape[0]
    inputs = state.inputs.at[state.count % window].set(x)
    seen = jnp.arange(window) < state.count + 1
    fresh = outer_sum(jacobians(readout, phi, inputs), seen)
    base = state.precision if variant == "markov" else damping * jnp.eye(fresh.shape[0])
    return LaplaceState(inputs, state.count + 1, base + fresh)


def _cholesky(precision: jax.Array) -> jax.Array:
    return jnp.linalg.cholesky(precision + _JITTER * jnp.eye(precision.shape[-1]))


def log_det_precision(precision: jax.Array) -> jax.Array:
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(_cholesky(precision))))


def entropy(belief: GaussianBelief) -> jax.Array:
    """Differential entropy (nats) of ``N(mean, precision^-1)``."""
    m = belief.mean.shape[-1]
    return 0.5 * m * (1.0 + math.log(2.0 * math.pi)) - 0.5 * log_det_precision(belief.precision)


def kl_divergence(p: GaussianBelief, q: GaussianBelief) -> jax.Array:
    """``KL(p || q)`` between two Gaussians given by their precisions."""
    m = p.mean.shape[-1]
    chol_p = _cholesky(p.precision)
    # tr(Lambda_q Sigma_p) with Sigma_p = (L_p L_p^T)^{-1}
    trace = jnp.trace(jax.scipy.linalg.cho_solve((chol_p, True), q.precision))
    delta = p.mean - q.mean
    mahalanobis = delta @ q.precision @ delta
    log_det_ratio = log_det_precision(p.precision) - log_det_precision(q.precision)
    return 0.5 * (trace + mahalanobis - m + log_det_ratio)


def log_prob(belief: GaussianBelief, z: jax.Array) -> jax.Array:
    """Log density of ``z`` [m] under the belief."""
    m = belief.mean.shape[-1]
    delta = z - belief.mean
    return 0.5 * (
        log_det_precision(belief.precision)
        - delta @ belief.precision @ delta
        - m * math.log(2.0 * math.pi)
    )
