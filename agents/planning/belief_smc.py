"""Belief-SMC (source Alg. 3): SMC over hyper-states (s, phi) with nested belief particles.

A ``BeliefModel`` is the set of callbacks a belief plugs in with: an exact conjugate posterior
(tests) and learned networks (``agents/networks``) offer the same functions. ``phi`` is any
fixed-shape pytree (Beta counts, or the mean and log-std of a diagonal Gaussian), a latent
``M`` is one draw of the unknown task, and the state ``s`` holds what is known for certain
(e.g. the best outcome so far and the step count).

The planner is the SMC of ``agents.planning.smc`` run on a hyper-state model:

- each hyper-state carries ``K_Omega`` latents ``M ~ b_q(. | phi)``, regenerated every step,
  with nested log-weights from the one-step correction of Eq. 4.7-4.8
  ``log w_omega = log b_q(M | phi_prev) + log p(h_t | s_t, M) - log b_q(M | phi)``;
- the prior policy, Q and the value are the nested-weighted mixtures over those latents, so
  the particle weight ``log pi+/q + (r + V+(s', phi') - V+(s, phi)) / tau`` is Corollary 4.3
  with the correlated (re-used) nested samples of the source;
- the reward in the weights is the reward model's MEAN under the nested mixture, while the
  imagined observation is sampled from the predictive and fed to the belief update.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from agents.planning.model import Model, Params, State
from agents.planning.smc import PlannerOutput, SMCConfig, run_smc

Belief = Any  # phi: a fixed-shape pytree
Latent = Any  # M: one sampled task
Action = jax.Array
Observation = jax.Array


class BeliefModel(NamedTuple):
    """Callbacks over ONE state/belief/latent; every function reads the same ``params``.

    update(params, phi, state, action, observation) -> phi'       the filter h_theta
    sample_latent(params, key, phi, num) -> latents [num, ...]      M ~ b_q(. | phi)
    log_density(params, phi, latent) -> []                          log b_q(M | phi)
    sample_observation(params, key, state, action, latent) -> obs   the predictive given M
    observation_mean(params, state, action, latent) -> obs          its mean ("believer")
    log_likelihood(params, state, action, obs, latent) -> []        log p(h_t | s_t, M)
    transition(params, state, action, obs) -> (next_state, terminal)   deterministic
    reward_mean(params, state, action, latent) -> []                E[r | s, a, M]
    sample_actions(params, key, state, latent, num) -> [num, *a]    prior atoms pi(. | s, M)
    log_prior(params, state, latent, action) -> []                  log pi(a | s, M)
    q_value(params, state, latent, action) -> []                    Q(s, M, a)
    value(params, state, latent) -> []                              V(s, M)
    """

    update: Callable[..., Belief]
    sample_latent: Callable[..., Latent]
    log_density: Callable[..., jax.Array]
    sample_observation: Callable[..., Observation]
    observation_mean: Callable[..., Observation]
    log_likelihood: Callable[..., jax.Array]
    transition: Callable[..., tuple[State, jax.Array]]
    reward_mean: Callable[..., jax.Array]
    sample_actions: Callable[..., Action]
    log_prior: Callable[..., jax.Array]
    q_value: Callable[..., jax.Array]
    value: Callable[..., jax.Array]


class HyperState(NamedTuple):
    state: State
    phi: Belief
    latents: Latent  # [K_Omega, ...]
    log_omega: jax.Array  # [K_Omega] normalised nested log-weights


def belief_config(num_particles: int, depth: int, **overrides) -> SMCConfig:
    """Alg. 3 settings: resampling every 2 steps, message-passing root values, and the
    trust-region proposal of Alg. 2 (set ``greediness=0`` for the plain prior)."""
    settings = dict(
        resampling_period=2, greediness=0.1, revived=True, message_passing=True, value_mix=0.5
    )
    return SMCConfig(num_particles=num_particles, depth=depth, **(settings | overrides))


def root_hyper_state(
    belief_model: BeliefModel,
    params: Params,
    key: jax.Array,
    state: State,
    phi: Belief,
    num_nested: int,
) -> HyperState:
    """The root: ``num_nested`` latents from b_q(phi) with uniform nested weights."""
    latents = belief_model.sample_latent(params, key, phi, num_nested)
    return HyperState(state, phi, latents, jnp.full((num_nested,), -jnp.log(num_nested)))


def hyper_state_model(belief_model: BeliefModel, temperature: float) -> Model:
    """The hyper-state MDP of Alg. 3 as a ``Model`` the SMC core can plan in."""
    bm = belief_model

    def over_latents(fn, params, hyper, *args):
        return jax.vmap(lambda latent: fn(params, hyper.state, latent, *args))(hyper.latents)

    def value(params, hyper):
        v = over_latents(bm.value, params, hyper)
        return temperature * jax.nn.logsumexp(hyper.log_omega + v / temperature)

    def log_prior(params, hyper, action):
        return jax.nn.logsumexp(hyper.log_omega + over_latents(bm.log_prior, params, hyper, action))

    def q_value(params, key, hyper, action):
        q = over_latents(bm.q_value, params, hyper, action)
        return jnp.sum(jnp.exp(hyper.log_omega) * q)

    def sample_actions(params, key, hyper, num):
        pick_key, atom_key = jax.random.split(key)
        picks = jax.random.categorical(pick_key, hyper.log_omega, shape=(num,))

        def one(k, pick):
            latent = jax.tree.map(lambda x: x[pick], hyper.latents)
            return bm.sample_actions(params, k, hyper.state, latent, 1)[0]

        return jax.vmap(one)(jax.random.split(atom_key, num), picks)

    def step(params, key, hyper, action):
        pick_key, obs_key, latent_key = jax.random.split(key, 3)
        reward_means = jax.vmap(lambda m: bm.reward_mean(params, hyper.state, action, m))(
            hyper.latents
        )
        reward = jnp.sum(jnp.exp(hyper.log_omega) * reward_means)
        pick = jax.random.categorical(pick_key, hyper.log_omega)
        latent = jax.tree.map(lambda x: x[pick], hyper.latents)
        observation = bm.sample_observation(params, obs_key, hyper.state, action, latent)
        next_state, terminal = bm.transition(params, hyper.state, action, observation)
        phi = bm.update(params, hyper.phi, hyper.state, action, observation)
        num_nested = hyper.log_omega.shape[0]
        latents = bm.sample_latent(params, latent_key, phi, num_nested)

        def log_correction(m):
            return (
                bm.log_density(params, hyper.phi, m)
                + bm.log_likelihood(params, hyper.state, action, observation, m)
                - bm.log_density(params, phi, m)
            )

        log_omega = jax.nn.log_softmax(jax.vmap(log_correction)(latents))
        return HyperState(next_state, phi, latents, log_omega), reward, terminal

    return Model(sample_actions, log_prior, q_value, value, step)


def run_belief_smc(
    params: Params,
    key: jax.Array,
    state: State,
    phi: Belief,
    *,
    belief_model: BeliefModel,
    config: SMCConfig,
    num_nested: int,
) -> PlannerOutput:
    """Plan from one (s, phi) root (pure; vmap or jit it, or call ``belief_smc_policy``)."""
    root_key, plan_key = jax.random.split(key)
    root = root_hyper_state(belief_model, params, root_key, state, phi, num_nested)
    model = hyper_state_model(belief_model, config.temperature)
    return run_smc(params, plan_key, root, model=model, config=config)


@functools.partial(
    jax.jit, static_argnames=("belief_model", "config", "num_nested", "params_batched")
)
def belief_smc_policy(
    params: Params,
    key: jax.Array,
    states: State,
    phis: Belief,
    *,
    belief_model: BeliefModel,
    config: SMCConfig,
    num_nested: int = 8,
    params_batched: bool = False,
) -> PlannerOutput:
    """Plan from a batch of roots ``states [R, ...]``, ``phis [R, ...]`` in one call."""
    batch = jax.tree.leaves(phis)[0].shape[0]
    plan = functools.partial(
        run_belief_smc, belief_model=belief_model, config=config, num_nested=num_nested
    )
    in_axes = (0 if params_batched else None, 0, 0, 0)
    return jax.vmap(plan, in_axes)(params, jax.random.split(key, batch), states, phis)
