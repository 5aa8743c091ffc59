"""A GP on the outcome decoder's residuals: the decoder's predictive as the GP's prior.

The learned decoder is smooth where the data are not: after 20 uniform designs of a 1-D
task its predictive RMSE on a grid was 0.22 where an exact GP's was 0.04-0.05, and at D = 2
it barely moved (``benchmarks/belief_fit``). Conditioning a GP on the remembered
observations, with the decoder's mean as prior mean and its std as prior scale, keeps
everything the decoder learned from the prior (where the optimum tends to be, how large the
outcomes are) and makes the predictive interpolate what was measured.

The kernel is ``k(x, x') = a s(x) s(x') m(x, x')``: ``s`` the decoder's predictive std,
``m`` the unit Matérn-5/2 of ``agents.baselines.gp_model`` with an isotropic length-scale
among ``LENGTHSCALES``, and ``a`` an amplitude that says how far off the decoder's std was
where it was checked. The scaled residuals ``(y - mu(x)) / s(x)`` are the data; for each
length-scale ``a`` is the MAP estimate in closed form under the prior density
``a^(-PRIOR_COUNT / 2) exp(-PRIOR_COUNT / (2 a))`` (inverse-gamma in shape, mode 1, worth
``PRIOR_COUNT`` residuals). The predictive averages the length-scales, each weighted by its
score (evidence and prior at its MAP ``a``; a uniform prior over the grid). With nothing
observed ``a`` is 1 and the corrected predictive is the decoder's own.

Against keeping the best-scoring length-scale alone (seeds 4242 and 1000003, 128 tasks per
cell, paired 99% BCa intervals), averaging lowered the mean cumulative regret of 1-D
campaigns in cumulative mode (fourier 7.75 to 6.48 and 7.21 to 6.60, both significant; gp
4.84 to 4.61 and 6.06 to 5.40), tied at D = 4 (gp 42.3 to 43.0 and 43.4 to 41.1) and moved
D = 2 both ways within the intervals (fourier 8.47 to 7.76 and 8.39 to 8.62, gp 15.9 to
16.5 and 16.2 to 16.7). In best_found mode it lowered the median simple regret at T = 10 at
D = 2 (gp 0.39 to 0.16 and 0.28 to 0.20, fourier 0.19 to 0.11 and 0.19 to 0.20) and in all
four D = 4 cells (gp 1.92 to 1.79), tied in 1-D, and raised the 1-D gp cumulative regret
(6.51 to 6.90 and 6.61 to 7.22, significant) while finding its optimum more often (mean
final simple regret 0.006 to 0.000-0.001, significant). A single committed length-scale
extrapolates with the confidence of the one explanation the few points favour; the average
keeps the doubt the points leave. Its ten residual predictions per query instead of two
raised the median proposal time after 10 observations from 3.5-6.3 ms to 5.3-7.6 ms (D = 1,
2, 4, both modes, two alternating in-process runs of 100 proposals each); predicting through
the inverse Cholesky factors (``ResidualFit.chol_inverse``) brought it to 4.8-7.0 ms.

The hosted agents condition two decoders this way, the one that reads the memory and the
one that answers from the latent alone, and plan with the ``mixture`` of the two.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from agents.baselines.gp_model import GPData, GPParams, GPPosterior, condition, predict
from agents.networks.heads import Gaussian

# Frame units (the unit cube): from finer than the training priors' shortest (0.1, the
# ``gp`` prior) to longer than a fourier task's slowest wave. Isotropic, though the ``gp``
# prior draws a length-scale per dimension: adding 11 per-dimension vectors (a Halton set,
# log-uniform in the same range) to the average lowered the cumulative regret within the
# intervals in 10 of 12 cells of cumulative mode (fourier D=4 11.18 to 10.91, gp D=4 split:
# 41.1 to 42.6 and 43.0 to 41.7) but raised the best_found median simple regret at T = 10 at
# D = 2 (gp 0.16 to 0.23 and 0.20 to 0.22, fourier 0.11 to 0.15) and took about 1.5x the
# proposal time (seeds 4242 and 1000003, 128 tasks per cell).
LENGTHSCALES = (0.05, 0.1, 0.2, 0.4, 0.8)
LOG_NOISE = math.log(1e-3)  # variance of the scaled residuals: the tasks are noise-free


# Against a fixed amplitude of 1 (validation seeds 4242 and 1000003, 128 tasks per cell,
# paired 99% BCa intervals): in cumulative mode the mean cumulative regret fell in 9 of 12
# cells (fourier D=2 9.18 to 8.47 significantly; gp D=1 6.58 to 6.00 and 6.56 to 6.18), the
# three rises (gp D=2 and D=4) within their intervals; in best_found mode the median simple
# regret at T = 10 fell in 10 of 12 cells (1-D by 1.4-2.3x) and the cumulative regret
# significantly in four.
# One cell got worse: the final simple regret of gp D=2 in cumulative mode on one seed
# (0.37 to 0.47). Flooring the amplitude at 1 lost most of the gain (fourier D=2 back to
# 9.15), so a decoder that proved more accurate than its std said is believed.
PRIOR_COUNT = 2.0


class ResidualFit(NamedTuple):
    """One fit per length-scale of ``LENGTHSCALES`` (leading axis [L])."""

    posterior: GPPosterior  # the unit-amplitude GP of the scaled residuals
    log_amplitude: jax.Array  # [L] log ``a``: the residuals' variance relative to s(x)^2
    log_weight: jax.Array  # [L] normalised log posterior weight of the length-scale
    # [L, S, S] inverse of each Cholesky factor for ``gp_model.predict`` (the ascent
    # predicts dozens of times per fit)
    chol_inverse: jax.Array


def _fit_amplitude(params: GPParams, data: GPData) -> tuple[GPPosterior, jax.Array, jax.Array]:
    """The residual fit at one length-scale and its log evidence plus log prior. The Gram
    matrix is ``a`` times the unit one (the noise is relative), so one Cholesky serves every
    ``a`` and the MAP ``a`` is ``(y K^-1 y + PRIOR_COUNT) / (n + PRIOR_COUNT)``."""
    posterior = condition(params, data)
    count = jnp.sum(data.mask)
    quadratic = data.y @ posterior.alpha
    amplitude = (quadratic + PRIOR_COUNT) / (count + PRIOR_COUNT)
    log_amplitude = jnp.log(amplitude)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diag(posterior.chol))) + count * log_amplitude
    log_prior = -0.5 * PRIOR_COUNT * (log_amplitude + 1.0 / amplitude)
    score = -0.5 * quadratic / amplitude - 0.5 * log_det + log_prior
    return posterior, log_amplitude, score


def fit(
    decoder: Callable[[jax.Array], Gaussian], x: jax.Array, y: jax.Array, mask: jax.Array
) -> ResidualFit:
    """The GP fit of the scaled residuals of observations ``x`` [S, A], ``y`` [S] where
    ``mask`` [S] is 1, under the decoder's predictive ``decoder(action) -> Gaussian``."""
    prior = jax.vmap(decoder)(x)
    scaled = (y - prior.mean) * jnp.exp(-prior.log_std) * mask
    data = GPData(x, scaled, mask)
    dim = x.shape[-1]
    grid = GPParams(
        jnp.log(jnp.asarray(LENGTHSCALES, jnp.float32))[:, None] * jnp.ones((1, dim)),
        jnp.full((len(LENGTHSCALES),), LOG_NOISE, jnp.float32),
    )
    posteriors, log_amplitudes, scores = jax.vmap(lambda params: _fit_amplitude(params, data))(grid)
    identity = jnp.eye(x.shape[0], dtype=jnp.float32)
    inverse = jax.vmap(lambda c: jax.scipy.linalg.solve_triangular(c, identity, lower=True))
    return ResidualFit(
        posteriors, log_amplitudes, jax.nn.log_softmax(scores), inverse(posteriors.chol)
    )


def corrected(residual: ResidualFit, prior: Gaussian, action: jax.Array) -> Gaussian:
    """The decoder's predictive ``prior`` at ``action`` [A], conditioned on the residuals:
    the latent (noise-free) posterior of the outcome there, averaged over the length-scales
    by their weights."""

    def one(posterior, log_amplitude, chol_inverse):
        mean, var = predict(posterior, action[None], chol_inverse)
        log_std = prior.log_std + 0.5 * (log_amplitude + jnp.log(var[0]))
        return Gaussian(prior.mean + jnp.exp(prior.log_std) * mean[0], log_std)

    per_scale = jax.vmap(one)(residual.posterior, residual.log_amplitude, residual.chol_inverse)
    return mixture(per_scale, residual.log_weight)


def mixture(components: Gaussian, log_weights: jax.Array | None = None) -> Gaussian:
    """The moment-matched mixture of Gaussians stacked on the leading axis [K], equal unless
    normalised ``log_weights`` [K] are given.

    ``BeliefPlanning.corrected_outcome`` mixes two residual fits. Over the decoder as it
    reads the memory the residuals are in-sample (the decoder attended to the very points),
    so their amplitude says little about the decoder's error away from them; over the
    decoder from the latent alone they are honest, but that decoder was trained to be
    read beside the memory and its mean is rougher. Neither predictive was calibrated: on
    validation campaigns (seed 4242, cumulative mode, after 10 experiments) the truth's
    z-score far from the data had an RMS of 2.9 (fourier D=1) and 1.6-1.9 (gp D=1, fourier
    D=2, gp D=4) under the first. The mixture keeps both means and adds their
    disagreement to the variance, so where the two priors differ the planner looks.

    Against the first alone (seeds 4242 and 1000003, 128 tasks per cell, paired 99% BCa
    intervals): in best_found mode the median simple regret at T = 10 of 1-D campaigns
    fell 6-18x (fourier 0.0015 to 0.00008, gp 0.00031 to 0.00002) and the mean cumulative
    regret fell in 10 of 12 cells (by 3.2-3.8 in 1-D, significantly in 6); in cumulative
    mode the mean cumulative regret fell in 7 of the 8 cells with D >= 2 (gp D=4: 45.8 to
    43.2 and 44.9 to 42.3; fourier D=4 12.4 to 11.4 significantly) and rose in 1-D
    (fourier 6.7 to 7.2 and 7.0 to 7.8; gp 4.9 to 6.1 significantly, 5.3 to 4.9). The mean
    final simple regret of 1-D campaigns rose in both modes (best_found: 0 to 0.006-0.014,
    significantly in all four), the price of a less wasteful search there. The latent
    decoder's fit alone lost more of the 1-D final regret (gp, cumulative: 0.08 to 0.21).
    A third component, the same fit over a flat prior (mean 0, std 1: a plain GP of the
    standardised outcomes), moved the cumulative regret both ways within the intervals in
    cumulative mode (fourier D=4 11.42 to 11.17, gp D=4 42.18 to 42.99) and in best_found
    mode raised the median simple regret at T = 10 at D = 4 (fourier 0.41 to 0.48 and
    0.41 to 0.46, gp 1.66 to 1.86), though it lowered the 1-D cumulative regret there."""
    count = components.mean.shape[0]
    weights = jnp.full((count,), 1.0 / count) if log_weights is None else jnp.exp(log_weights)
    mean = weights @ components.mean
    second = weights @ (components.mean**2 + jnp.exp(2.0 * components.log_std))
    return Gaussian(mean, 0.5 * jnp.log(jnp.maximum(second - mean**2, 1e-12)))
