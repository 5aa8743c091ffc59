"""VRNN baseline head (source Ch. 2, App. 2.B.2): a Gaussian belief predicted directly.

Where the Laplace belief derives its covariance from the curvature of a trained network,
the VRNN (Chung et al. 2015) learns it: a linear map from the recurrent features to the mean
and log-std of a diagonal Gaussian ``q(Z_t | h_<t)`` (the belief head of
``agents.networks.model.BeliefAgentNet``), trained with the ELBO

    E_{z ~ q_t} log p(y_t | z, x_t) - beta KL(q_t || sg[q_{t-1}]),

the stop-gradient on the previous posterior keeping past beliefs from fitting future data
(source App. 2.B.1). The source's full-covariance Cayley parameterisation is not used; the
diagonal ablation is (the one the rest of this project's belief models use too).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from agents.networks.heads import Gaussian, gaussian_kl

KL_WEIGHT = 1e-2  # beta: the source picked 1e-2; larger values collapsed the posterior


def standard_prior(latent: int) -> Gaussian:
    return Gaussian(jnp.zeros((latent,)), jnp.zeros((latent,)))


def consecutive_priors(beliefs: Gaussian) -> Gaussian:
    """Time-major beliefs [T, L] -> their priors [T, L]: N(0, I) first, then sg[q_{t-1}]."""
    latent = beliefs.mean.shape[-1]
    first = standard_prior(latent)
    shifted = jax.tree.map(
        lambda f, b: jnp.concatenate([f[None], jax.lax.stop_gradient(b[:-1])]), first, beliefs
    )
    return Gaussian(*shifted)


def negative_elbo(
    log_likelihood: jax.Array, beliefs: Gaussian, kl_weight: float = KL_WEIGHT
) -> tuple[jax.Array, jax.Array]:
    """``(-ELBO, mean KL)`` from per-step log-likelihoods [T] of a posterior sample and the
    time-major beliefs [T, L] that produced them."""
    kl = gaussian_kl(beliefs, consecutive_priors(beliefs))
    return jnp.mean(kl_weight * kl - log_likelihood), jnp.mean(kl)
