"""Small environments the planner tests share (true models with known answers)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from agents.planning.belief_smc import BeliefModel
from agents.planning.model import (
    Model,
    categorical_prior,
    lookahead_q,
    uniform_box_prior,
    zero_value,
)


def constant_model(num_actions: int, logits=None, rewards=None, terminal: bool = False) -> Model:
    """A one-state model with a categorical prior: every action returns to the same state
    with reward ``rewards[a]`` (zeros by default) and V = 0. With ``terminal`` the first
    step ends, so Q(a) = rewards[a] exactly."""
    logits = jnp.zeros(num_actions) if logits is None else jnp.asarray(logits, jnp.float32)
    rewards = jnp.zeros(num_actions) if rewards is None else jnp.asarray(rewards, jnp.float32)
    sample_actions, log_prior = categorical_prior(lambda params, state: logits)

    def step(params, key, state, action):
        return state, rewards[action], jnp.bool_(terminal)

    return Model(sample_actions, log_prior, lookahead_q(step, zero_value), zero_value, step)


class BanditState(NamedTuple):
    steps_left: jax.Array  # [] int32


def beta_bernoulli_belief(num_arms: int) -> BeliefModel:
    """The exact Beta posterior of a Bernoulli bandit as a ``BeliefModel``: phi = counts
    [num_arms, 2] (successes + a, failures + b), latent = arm means [num_arms], the reward
    is the outcome, a uniform prior policy, the myopic Q = theta_a, and V = 0 (the planning
    depth covers the whole remaining horizon)."""

    def log_density(params, phi, theta):
        return jnp.sum(jax.scipy.stats.beta.logpdf(theta, phi[:, 0], phi[:, 1]))

    def log_likelihood(params, state, action, outcome, theta):
        p = theta[action]
        return outcome * jnp.log(p) + (1.0 - outcome) * jnp.log1p(-p)

    def transition(params, state, action, outcome):
        steps_left = state.steps_left - 1
        return BanditState(steps_left), steps_left <= 0

    return BeliefModel(
        update=lambda params, phi, state, action, y: phi.at[action].add(jnp.stack([y, 1 - y])),
        sample_latent=lambda params, key, phi, num: jnp.clip(
            jax.random.beta(key, phi[:, 0], phi[:, 1], (num, num_arms)), 1e-6, 1 - 1e-6
        ),
        log_density=log_density,
        sample_observation=lambda params, key, state, action, theta: jax.random.bernoulli(
            key, theta[action]
        ).astype(jnp.float32),
        observation_mean=lambda params, state, action, theta: theta[action],
        log_likelihood=log_likelihood,
        transition=transition,
        reward_mean=lambda params, state, action, theta: theta[action],
        sample_actions=lambda params, key, state, theta, num: jax.random.randint(
            key, (num,), 0, num_arms
        ),
        log_prior=lambda params, state, theta, action: -jnp.log(jnp.float32(num_arms)),
        q_value=lambda params, state, theta, action: theta[action],
        value=lambda params, state, theta: jnp.zeros((), jnp.float32),
    )


def bayes_optimal_q(counts: tuple[tuple[float, float], ...], horizon: int) -> list[float]:
    """Exact Bayes-optimal Q of each first arm by dynamic programming over count states."""

    @functools.cache
    def value(counts, steps):
        if steps == 0:
            return 0.0
        return max(q_values(counts, steps))

    def q_values(counts, steps):
        out = []
        for arm, (a, b) in enumerate(counts):
            p = a / (a + b)
            win = counts[:arm] + ((a + 1, b),) + counts[arm + 1 :]
            lose = counts[:arm] + ((a, b + 1),) + counts[arm + 1 :]
            out.append(p * (1 + value(win, steps - 1)) + (1 - p) * value(lose, steps - 1))
        return out

    return q_values(tuple(counts), horizon)


class LinearBelief(NamedTuple):
    mean: jax.Array  # [D] posterior mean of the weights
    precision: jax.Array  # [D, D]


def linear_gaussian_belief(dim: int, noise_std: float = 0.3) -> BeliefModel:
    """Exact Bayesian linear regression y = w . x + noise on the unit box: phi = the Gaussian
    posterior of w, the reward is y, a uniform box prior, Q = E[y | w], V = 0."""
    sample_actions, _ = uniform_box_prior(dim)
    noise_var = noise_std**2

    def covariance(phi):
        return jnp.linalg.inv(phi.precision)

    def sample_latent(params, key, phi, num):
        chol = jnp.linalg.cholesky(covariance(phi))
        return phi.mean + jax.random.normal(key, (num, dim)) @ chol.T

    def log_density(params, phi, w):
        return jax.scipy.stats.multivariate_normal.logpdf(w, phi.mean, covariance(phi))

    def update(params, phi, state, x, y):
        precision = phi.precision + jnp.outer(x, x) / noise_var
        mean = jnp.linalg.solve(precision, phi.precision @ phi.mean + x * y / noise_var)
        return LinearBelief(mean, precision)

    return BeliefModel(
        update=update,
        sample_latent=sample_latent,
        log_density=log_density,
        sample_observation=lambda params, key, state, x, w: (
            w @ x + noise_std * jax.random.normal(key)
        ),
        observation_mean=lambda params, state, x, w: w @ x,
        log_likelihood=lambda params, state, x, y, w: jax.scipy.stats.norm.logpdf(
            y, w @ x, noise_std
        ),
        transition=lambda params, state, x, y: (
            BanditState(state.steps_left - 1),
            state.steps_left <= 1,
        ),
        reward_mean=lambda params, state, x, w: w @ x,
        sample_actions=lambda params, key, state, w, num: sample_actions(params, key, state, num),
        log_prior=lambda params, state, w, x: jnp.zeros((), jnp.float32),
        q_value=lambda params, state, w, x: w @ x,
        value=lambda params, state, w: jnp.zeros((), jnp.float32),
    )
