"""A small exact GP regression in JAX: Matérn-5/2 ARD kernel, MAP hyperparameters, Cholesky.

Data live in fixed-capacity buffers (``capacity``: the next power of two >= n, at least 8)
with a mask, so one compiled function serves every campaign step up to the capacity. Masked
rows are decoupled from the rest (unit diagonal, zero targets): they change neither the
posterior nor the log-determinant, and the marginal likelihood only by a constant that we
remove. Outcomes are expected standardised by the caller (zero mean, unit variance), and the
kernel's signal variance is that unit variance, as in BoTorch 0.18's SingleTaskGP (no
outputscale): a fitted one grew to 1.3-3.7 on fourier tasks, and gp-ei explored more for no
gain (cumulative regret 14.5 instead of 13.8 on 90 4-D tuning tasks).

Hyperparameters are MAP estimates under the priors of BoTorch's SingleTaskGP: length-scale
LogNormal(sqrt(2) + log(d) / 2, sqrt(3)) and noise variance LogNormal(-4, 1), as densities
of the values (as gpytorch evaluates them; as densities of the logs, their modes would sit
e^3 and e times higher, and that smoother, noisier fit stops short of the optimum). The
search runs in log space, clipped to bounds that keep float32 Cholesky factors stable: Adam
from a few starts, the best fit kept.

On CPU, jaxlib's Cholesky and triangular-solve kernels call the LAPACK/BLAS of scipy's
OpenBLAS, which goes multi-threaded from about 32 rows; on a loaded machine every such call
then waits for its helper threads to be scheduled (20-90 ms instead of 20-50 us), so a fit
of 400 gradient steps took seconds. Importing this module limits OpenBLAS to one thread.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.linalg  # noqa: F401  loads scipy's OpenBLAS now, so the limit below reaches it
import threadpoolctl

LOG_LENGTHSCALE_BOUNDS = (math.log(5e-3), math.log(1e2))
LOG_NOISE_BOUNDS = (math.log(1e-4), math.log(1.0))
_LOG_2PI = math.log(2.0 * math.pi)

threadpoolctl.threadpool_limits(1, user_api="blas")


class GPParams(NamedTuple):
    log_lengthscale: jax.Array  # [d]
    log_noise: jax.Array  # [] log noise variance (the signal variance is 1)


class GPData(NamedTuple):
    x: jax.Array  # [capacity, d]
    y: jax.Array  # [capacity], standardised, zero where masked
    mask: jax.Array  # [capacity] float, 1 for real (or fantasised) observations


class GPPosterior(NamedTuple):
    params: GPParams
    data: GPData
    chol: jax.Array  # [capacity, capacity] lower Cholesky factor of the masked Gram matrix
    alpha: jax.Array  # [capacity] (K + noise I)^-1 y


def capacity(n: int) -> int:
    return max(8, 1 << max(n - 1, 0).bit_length())


def pad(x: np.ndarray, y: np.ndarray, size: int) -> GPData:
    """Observations [n, d], [n] -> a buffer of ``size`` rows with a mask."""
    n, d = x.shape
    xs = np.zeros((size, d), np.float32)
    ys = np.zeros(size, np.float32)
    mask = np.zeros(size, np.float32)
    xs[:n], ys[:n], mask[:n] = x, y, 1.0
    return GPData(jnp.asarray(xs), jnp.asarray(ys), jnp.asarray(mask))


def default_params(dim: int) -> GPParams:
    return GPParams(
        jnp.full(dim, math.log(0.3 * math.sqrt(dim)), jnp.float32),
        jnp.asarray(math.log(1e-2), jnp.float32),
    )


def matern52(params: GPParams, x1: jax.Array, x2: jax.Array) -> jax.Array:
    """Cross-covariance [n1, n2] (unit signal variance)."""
    scale = jnp.exp(params.log_lengthscale)
    diff = x1[:, None, :] / scale - x2[None, :, :] / scale
    # the floor keeps the gradient of sqrt finite at coincident points (k is flat there)
    r = jnp.sqrt(jnp.maximum(jnp.sum(diff**2, axis=-1), 1e-12)) * math.sqrt(5.0)
    return (1.0 + r + r**2 / 3.0) * jnp.exp(-r)


def _gram(params: GPParams, data: GPData) -> jax.Array:
    m = data.mask
    k = matern52(params, data.x, data.x) * m[:, None] * m[None, :]
    return k + jnp.diag(m * jnp.exp(params.log_noise) + (1.0 - m))


def condition(params: GPParams, data: GPData) -> GPPosterior:
    chol = jnp.linalg.cholesky(_gram(params, data))
    alpha = jax.scipy.linalg.cho_solve((chol, True), data.y * data.mask)
    return GPPosterior(params, data, chol, alpha)


def log_marginal_likelihood(params: GPParams, data: GPData) -> jax.Array:
    post = condition(params, data)
    y = data.y * data.mask
    n = jnp.sum(data.mask)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diag(post.chol)))
    return -0.5 * (y @ post.alpha) - 0.5 * log_det - 0.5 * n * _LOG_2PI


def log_prior(params: GPParams) -> jax.Array:
    """Up to a constant: LogNormal densities of the length-scales and the noise variance
    (the ``- log`` terms are the Jacobians from their logs to the values)."""
    dim = params.log_lengthscale.shape[0]
    loc = math.sqrt(2.0) + 0.5 * math.log(dim)
    log_lengthscale, log_noise = params.log_lengthscale, params.log_noise
    lengthscale = jnp.sum(-0.5 * (log_lengthscale - loc) ** 2 / 3.0 - log_lengthscale)
    noise = -0.5 * (log_noise + 4.0) ** 2 - log_noise
    return lengthscale + noise


def _clip(params: GPParams) -> GPParams:
    return GPParams(
        jnp.clip(params.log_lengthscale, *LOG_LENGTHSCALE_BOUNDS),
        jnp.clip(params.log_noise, *LOG_NOISE_BOUNDS),
    )


@partial(jax.jit, static_argnames=("restarts", "steps"))
def fit(
    data: GPData, key: jax.Array, start: GPParams, restarts: int = 4, steps: int = 100
) -> GPParams:
    """MAP hyperparameters: projected Adam on the log posterior from ``restarts`` >= 2 starts
    (``start``, e.g. the previous fit, then ``default_params``, the rest with random
    length-scales). Returns the best iterate seen, so a warm start never gets worse."""
    dim = data.x.shape[1]
    base = default_params(dim)
    jitter = jax.random.uniform(key, (restarts, dim), minval=math.log(0.05), maxval=math.log(2.0))
    starts = GPParams(
        jnp.concatenate([start.log_lengthscale[None], base.log_lengthscale[None], jitter[2:]]),
        jnp.concatenate([start.log_noise[None], jnp.full(restarts - 1, base.log_noise)]),
    )

    def loss(params: GPParams) -> jax.Array:
        n = jnp.maximum(jnp.sum(data.mask), 1.0)
        value = -(log_marginal_likelihood(params, data) + log_prior(params)) / n
        return jnp.where(jnp.isfinite(value), value, jnp.inf)

    optimiser = optax.adam(optax.cosine_decay_schedule(0.1, steps, alpha=0.05))

    def run(start: GPParams) -> tuple[GPParams, jax.Array]:
        def step(carry, _):
            params, state, best, best_loss = carry
            value, grads = jax.value_and_grad(loss)(params)
            better = value < best_loss
            best = jax.tree.map(lambda new, old: jnp.where(better, new, old), params, best)
            updates, state = optimiser.update(grads, state)
            params = _clip(optax.apply_updates(params, updates))
            return (params, state, best, jnp.minimum(value, best_loss)), None

        carry = (start, optimiser.init(start), start, jnp.inf)
        (params, _, best, best_loss), _ = jax.lax.scan(step, carry, length=steps)
        last_loss = loss(params)
        keep_last = last_loss < best_loss
        best = jax.tree.map(lambda new, old: jnp.where(keep_last, new, old), params, best)
        return best, jnp.minimum(last_loss, best_loss)

    # mapped, not vmapped: unbatched solves stay on LAPACK (agents/cpu_linalg.py), 1.2-1.4x
    # faster than the batched loop here
    fitted, losses = jax.lax.map(run, starts)
    return jax.tree.map(lambda leaf: leaf[jnp.argmin(losses)], fitted)


def predict(
    post: GPPosterior, xq: jax.Array, chol_inverse: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Latent (noise-free) posterior mean and variance at ``xq`` [Q, d]. A caller that
    predicts many times per posterior may pass the inverse of ``post.chol``: a product then
    replaces the triangular solve, which is slow for small matrices on CPU."""
    k_cross = matern52(post.params, xq, post.data.x) * post.data.mask[None, :]
    mean = k_cross @ post.alpha
    if chol_inverse is None:
        v = jax.scipy.linalg.solve_triangular(post.chol, k_cross.T, lower=True)
    else:
        v = chol_inverse @ k_cross.T
    var = 1.0 - jnp.sum(v**2, axis=0)
    return mean, jnp.maximum(var, 1e-10)


def covariance(post: GPPosterior, xq: jax.Array) -> jax.Array:
    """Latent posterior covariance [Q, Q] at ``xq``."""
    k_cross = matern52(post.params, xq, post.data.x) * post.data.mask[None, :]
    v = jax.scipy.linalg.solve_triangular(post.chol, k_cross.T, lower=True)
    return matern52(post.params, xq, xq) - v.T @ v


@jax.jit
def believe(post: GPPosterior, x: jax.Array) -> GPPosterior:
    """Kriging believer: add ``x`` with its posterior mean as the outcome, hyperparameters kept.
    The buffer must have a free row."""
    mean, _ = predict(post, x[None])
    slot = jnp.sum(post.data.mask).astype(jnp.int32)
    data = GPData(
        post.data.x.at[slot].set(x),
        post.data.y.at[slot].set(mean[0]),
        post.data.mask.at[slot].set(1.0),
    )
    return condition(post.params, data)


def sample_joint(post: GPPosterior, xq: jax.Array, key: jax.Array) -> jax.Array:
    """One joint latent posterior sample at ``xq`` [Q, d]; the eigendecomposition (negative
    eigenvalues clipped) stays valid where the covariance is numerically singular."""
    mean, _ = predict(post, xq)
    eigenvalues, vectors = jnp.linalg.eigh(covariance(post, xq))
    noise = jax.random.normal(key, mean.shape)
    return mean + vectors @ (jnp.sqrt(jnp.maximum(eigenvalues, 0.0)) * noise)
