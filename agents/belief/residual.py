"""A GP on the outcome decoder's residuals: the decoder's predictive as the GP's prior.

The learned decoder is smooth where the data are not: after 20 uniform designs of a 1-D
task its predictive RMSE on a grid was 0.22 where an exact GP's was 0.04-0.05, and at D = 2
it barely moved (``benchmarks/belief_fit``). Conditioning a GP on the remembered
observations, with the decoder's mean as prior mean and its std as prior scale, keeps
everything the decoder learned from the prior (where the optimum tends to be, how large the
outcomes are) and makes the predictive interpolate what was measured.

The kernel is ``k(x, x') = s(x) s(x') m(x, x')``: ``s`` the decoder's predictive std and
``m`` the unit Matérn-5/2 of ``agents.baselines.gp_model``, with an isotropic length-scale
chosen among ``LENGTHSCALES`` by marginal likelihood. With nothing observed the corrected
predictive is the decoder's own. The scaled residuals ``(y - mu(x)) / s(x)`` are the data.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from agents.baselines.gp_model import (
    GPData,
    GPParams,
    GPPosterior,
    condition,
    log_marginal_likelihood,
    predict,
)
from agents.networks.heads import Gaussian

# Frame units (the unit cube): from finer than the training priors' shortest (0.1, the
# ``gp`` prior) to longer than a fourier task's slowest wave.
LENGTHSCALES = (0.05, 0.1, 0.2, 0.4, 0.8)
LOG_NOISE = math.log(1e-3)  # variance of the scaled residuals: the tasks are noise-free


def fit(
    decoder: Callable[[jax.Array], Gaussian], x: jax.Array, y: jax.Array, mask: jax.Array
) -> GPPosterior:
    """The GP posterior of the scaled residuals of observations ``x`` [S, A], ``y`` [S]
    where ``mask`` [S] is 1, under the decoder's predictive ``decoder(action) -> Gaussian``."""
    prior = jax.vmap(decoder)(x)
    scaled = (y - prior.mean) * jnp.exp(-prior.log_std) * mask
    data = GPData(x, scaled, mask)
    dim = x.shape[-1]
    grid = GPParams(
        jnp.log(jnp.asarray(LENGTHSCALES, jnp.float32))[:, None] * jnp.ones((1, dim)),
        jnp.full((len(LENGTHSCALES),), LOG_NOISE, jnp.float32),
    )
    evidence = jax.vmap(lambda params: log_marginal_likelihood(params, data))(grid)
    chosen = jax.tree.map(lambda leaf: leaf[jnp.argmax(evidence)], grid)
    return condition(chosen, data)


def corrected(residual: GPPosterior, prior: Gaussian, action: jax.Array) -> Gaussian:
    """The decoder's predictive ``prior`` at ``action`` [A], conditioned on the residuals:
    the latent (noise-free) posterior of the outcome there."""
    mean, var = predict(residual, action[None])
    std = jnp.exp(prior.log_std)
    return Gaussian(prior.mean + std * mean[0], prior.log_std + 0.5 * jnp.log(var[0]))
