"""The learned belief-augmented MDP the planner searches: hyper-states ``(s, phi)``.

A particle of the planner is a ``HyperState``: the sequence-model carry, the Gaussian belief
``b_q(M | phi)`` it implies, and the task-independent features (step, best so far, mode,
mask). One imagined step (ALGORITHMS.md section 5) samples a task latent ``M ~ b_q``, takes
the reward from the outcome decoder's *mean* (expected improvement in ``best_found`` mode),
imagines an outcome from the decoder's predictive, and advances the belief with the
sequence model, exactly as a real observation does (``absorb``).

Training and the hosted agents plan with ``model``, the decoder alone; the hosted
``varibased`` agent then climbs an acquisition of ``corrected_outcome``, the decoder's
predictive conditioned on the observations the carry's memory holds
(``agents.belief.residual``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.scipy.stats import norm

from agents.belief import residual
from agents.networks.heads import (
    Gaussian,
    box_log_prob,
    box_sample,
    gaussian_log_prob,
    gaussian_sample,
)
from agents.networks.model import BeliefAgentNet, initial_carry
from agents.networks.sequence import Carry
from agents.planning.model import Model, network_model
from agents.planning.smc import action_probs
from agents.training.tasks import (
    Features,
    Group,
    TaskFamily,
    advance,
    feature_vector,
    initial_features,
)


class HyperState(NamedTuple):
    carry: Carry
    belief: Gaussian  # b_q(M | phi_t): what the next action is chosen under
    features: Features


def expected_improvement(dist: Gaussian, best: jax.Array) -> jax.Array:
    """E[max(0, y - best)] for y ~ N(mean, std^2)."""
    std = jnp.exp(dist.log_std)
    z = (dist.mean - best) / std
    return (dist.mean - best) * norm.cdf(z) + std * norm.pdf(z)


def uniform_mixture(log_policy: jax.Array, log_uniform: jax.Array, share: float) -> jax.Array:
    """log((1 - share) * policy + share * uniform) from the two log-densities."""
    if share == 0.0:
        return log_policy
    return jnp.logaddexp(jnp.log1p(-share) + log_policy, jnp.log(share) + log_uniform)


def categorical_mixture(scores: jax.Array, live: jax.Array, share: float) -> jax.Array:
    """Log-probabilities of a choice among the ``live`` entries: the softmax of ``scores``
    over them, mixed with a uniform draw among them by ``share``."""
    log_policy = jax.nn.log_softmax(jnp.where(live, scores, -jnp.inf))
    log_uniform = jnp.where(live, -jnp.log(jnp.sum(live)), -jnp.inf)
    return uniform_mixture(log_policy, log_uniform, share)


class BeliefPlanning:
    """Network + family bundle: the planner ``Model`` and the functions acting needs.

    Build one per (network, family) and reuse it: the planner treats ``model`` as a static
    jit argument hashed by identity.
    """

    def __init__(self, net: BeliefAgentNet, family: TaskFamily, uniform_share: float = 0.0):
        """``uniform_share``: the share of the planner's prior atoms drawn uniformly from the
        design space instead of from the policy head, a defensive mixture that keeps the
        search looking beyond where a confident (and possibly wrong) policy points."""
        if not 0.0 <= uniform_share < 1.0:
            raise ValueError(f"uniform_share must lie in [0, 1), got {uniform_share}")
        self.net, self.family, self.uniform_share = net, family, uniform_share
        self.model: Model = network_model(
            self._sample_actions, self._log_prior, self._value, self._imagine, discount=1.0
        )

    # --- frame conversions ------------------------------------------------------------
    def action_vector(self, action: jax.Array) -> jax.Array:
        """Planner action (box point [A] or arm index) -> the network's action frame [A]."""
        if self.family.action_kind == "box":
            return action
        return jax.nn.one_hot(action, self.family.action_dim)

    def decision(self, atoms: jax.Array, probs: jax.Array) -> jax.Array:
        """The planner action taken from root atoms [K, ...] and their probabilities [K]:
        the most probable point in a box; the arm with the most mass among arms, where atoms
        that repeat an arm add up (the single most probable of 64 atoms is a noisy pick: on
        512 validation bandits, k=2, T=50, it cost 0.06 +- 0.03 cumulative regret)."""
        if self.family.action_kind == "box":
            return atoms[jnp.argmax(probs)]
        return jnp.argmax(action_probs(atoms, probs, self.family.action_dim))

    def features(self, state: HyperState) -> jax.Array:
        return feature_vector(state.features, self.family)

    # --- hyper-state transitions ------------------------------------------------------
    def initial(self, params, group: Group, best_found: jax.Array) -> HyperState:
        """The hyper-state of a fresh task: the initial carry reads an empty first input."""
        features = initial_features(group.mask(self.family.action_dim), best_found)
        return self._encode(params, initial_carry(self.net.config), features, None, 0.0, True)

    def absorb(self, params, state: HyperState, action_vec, outcome) -> HyperState:
        """One observed (standardised) outcome of the frame action ``action_vec``."""
        features = advance(state.features, action_vec, outcome)
        return self._encode(params, state.carry, features, action_vec, outcome, False)

    def absorb_history(
        self, params, start: HyperState, actions: jax.Array, outcomes: jax.Array, count
    ) -> tuple[HyperState, Gaussian]:
        """``absorb`` of the last ``count`` of ``L`` observations (``actions`` [L, A],
        ``outcomes`` [L], left-padded) into the fresh hyper-state ``start``, with the whole
        history in one parallel sequence-model call (``encode``) instead of ``count`` steps;
        returns the hyper-state and the belief before the last observation.

        The call reads ``L + 1`` inputs: the padding, the empty first input that ``initial``
        reads (where the sequence resets, so the padding is forgotten), then the history."""
        length = outcomes.shape[0]
        real = jnp.arange(length) >= length - count

        def advanced(features, observation):
            action, outcome, keep = observation
            new = jax.tree.map(
                lambda n, o: jnp.where(keep, n, o), advance(features, action, outcome), features
            )
            return new, feature_vector(new, self.family)

        first = start.features
        features, states = jax.lax.scan(advanced, first, (actions, outcomes, real))
        states = jnp.concatenate([feature_vector(first, self.family)[None], states])
        actions = jnp.concatenate([jnp.zeros_like(actions[:1]), actions])
        outcomes = jnp.concatenate([jnp.zeros((1,)), jnp.where(real, outcomes, 0.0)])
        resets = jnp.arange(length + 1) <= length - count
        carry, beliefs = self.net.apply(
            params, start.carry, actions, outcomes.astype(jnp.float32), states, resets,
            method="encode",
        )  # fmt: skip
        last, before = (jax.tree.map(lambda x, i=i: x[i], beliefs) for i in (length, length - 1))
        return HyperState(carry, last, features), before

    def _encode(self, params, carry, features, action_vec, outcome, reset) -> HyperState:
        if action_vec is None:
            action_vec = jnp.zeros((self.family.action_dim,), jnp.float32)
        carry, belief = self.net.apply(
            params,
            carry,
            action_vec,
            jnp.asarray(outcome, jnp.float32),
            feature_vector(features, self.family),
            jnp.asarray(reset),
            method="encode_step",
        )
        return HyperState(carry, belief, features)

    # --- predictive --------------------------------------------------------------------
    def outcome(self, params, latent, state: HyperState, action_vec) -> Gaussian:
        return self._decode(params, latent, state, action_vec, state.carry.memory)

    def _decode(self, params, latent, state: HyperState, action_vec, memory) -> Gaussian:
        return self.net.apply(
            params, latent, self.features(state), action_vec, memory, method="outcome"
        )

    def corrected_outcome(self, params, state: HyperState) -> Callable[[jax.Array], Gaussian]:
        """The predictive at the belief's mean latent, conditioned by
        ``agents.belief.residual`` on the observations the carry's memory holds (the
        decoder's own without a memory): the equal mixture of two residual GPs, one over
        the decoder as it reads the memory and one over the decoder from the latent alone
        (``residual.mixture`` says why both)."""
        latent = state.belief.mean
        memory = state.carry.memory
        if memory is None:
            return lambda action_vec: self.outcome(params, latent, state, action_vec)
        readouts = jax.tree.map(lambda *m: jnp.stack(m), memory, memory.forgotten())
        valid = memory.valid().astype(jnp.float32)

        def decoder(readout):
            return lambda action_vec: self._decode(params, latent, state, action_vec, readout)

        fits = jax.vmap(
            lambda readout: residual.fit(decoder(readout), memory.actions, memory.outcomes, valid)
        )(readouts)

        def predictive(action_vec):
            def one(readout, fit):
                return residual.corrected(fit, decoder(readout)(action_vec), action_vec)

            return residual.mixture(jax.vmap(one)(readouts, fits))

        return predictive

    def expected_reward(self, dist: Gaussian, features: Features) -> jax.Array:
        if self.family.outcome_kind == "bernoulli":
            return jax.nn.sigmoid(dist.mean)
        improvement = expected_improvement(dist, features.best)
        return jnp.where(features.best_found > 0, improvement, dist.mean)

    def sample_outcome(self, key, dist: Gaussian) -> jax.Array:
        if self.family.outcome_kind == "bernoulli":
            return jax.random.bernoulli(key, jax.nn.sigmoid(dist.mean)).astype(jnp.float32)
        return dist.mean + jnp.exp(dist.log_std) * jax.random.normal(key)

    def ascend_reward(
        self,
        params,
        key,
        state: HyperState,
        action,
        steps: int,
        learning_rate: float,
        starts: int = 0,
        raw_samples: int = 256,
        exploration: jax.Array | float = 0.0,
    ):
        """The best point, by the immediate expected reward of ``corrected_outcome`` plus
        ``exploration`` times its std (an upper confidence bound), among ``action`` [A], the
        ``starts`` best of ``raw_samples`` uniform points of the live cube (drawn with
        ``key``), and the ends of ``steps`` Adam steps up that score from each of them,
        inside the cube. The planner picks among a few dozen sampled atoms: the ascent
        settles the pick on the peak of the acquisition it came from, and the uniform starts
        reach the peaks that no atom was near."""
        mask = state.features.mask
        predictive = self.corrected_outcome(params, state)

        def reward(a):
            dist = predictive(a)
            return self.expected_reward(dist, state.features) + exploration * jnp.exp(dist.log_std)

        optimizer = optax.adam(learning_rate)

        def step(carry, _):
            a, opt_state = carry
            updates, opt_state = optimizer.update(-jax.grad(reward)(a) * mask, opt_state, a)
            return (jnp.clip(optax.apply_updates(a, updates), 0.0, 1.0) * mask, opt_state), None

        def ascend(a):
            return jax.lax.scan(step, (a, optimizer.init(a)), None, length=steps)[0][0]

        points = action[None]
        if starts:
            uniform = jax.random.uniform(key, (raw_samples, action.shape[-1])) * mask
            best = jax.lax.top_k(jax.vmap(reward)(uniform), starts)[1]
            points = jnp.concatenate([points, uniform[best]])
        candidates = jnp.concatenate([points, jax.vmap(ascend)(points)])
        return candidates[jnp.argmax(jax.vmap(reward)(candidates))]

    # --- planner callbacks ---------------------------------------------------------------
    def policy(self, params, state: HyperState):
        return self.net.apply(params, state.belief.mean, self.features(state), method="policy")

    def _sample_actions(self, params, key, state: HyperState, num: int):
        if self.family.action_kind != "box":
            return jax.random.categorical(key, self._arm_log_probs(params, state), shape=(num,))
        dist = self.policy(params, state)
        mask = state.features.mask
        batch = Gaussian(*(jnp.broadcast_to(p, (num,) + p.shape) for p in dist))
        if self.uniform_share == 0.0:
            return box_sample(key, batch) * mask
        policy_key, uniform_key, share_key = jax.random.split(key, 3)
        policy = box_sample(policy_key, batch) * mask
        uniform = jax.random.uniform(uniform_key, policy.shape) * mask
        chosen = jax.random.bernoulli(share_key, self.uniform_share, (num, 1))
        return jnp.where(chosen, uniform, policy)

    def _log_prior(self, params, state: HyperState, action):
        if self.family.action_kind != "box":
            return self._arm_log_probs(params, state)[action]
        log_policy = box_log_prob(self.policy(params, state), action, state.features.mask)
        # The uniform density on the unit cube of the live dims is 1.
        return uniform_mixture(log_policy, 0.0, self.uniform_share)

    def _arm_log_probs(self, params, state: HyperState) -> jax.Array:
        """Log-probabilities [A] of the live arms (``uniform_share`` of them uniform)."""
        live = state.features.mask > 0
        return categorical_mixture(self.policy(params, state), live, self.uniform_share)

    def _value(self, params, state: HyperState):
        return self.net.apply(params, state.belief.mean, self.features(state), method="value")

    def _imagine(self, params, key, state: HyperState, action):
        latent_key, outcome_key = jax.random.split(key)
        action_vec = self.action_vector(action)
        latent = gaussian_sample(latent_key, state.belief)
        dist = self.outcome(params, latent, state, action_vec)
        reward = self.expected_reward(dist, state.features)
        next_state = self.absorb(params, state, action_vec, self.sample_outcome(outcome_key, dist))
        return next_state, reward, next_state.features.t >= self.family.horizon

    # --- predictive over the belief (Monte Carlo over M ~ b_q) ----------------------------
    def _outcome_samples(self, params, key, state: HyperState, action_vec, samples: int):
        latents = gaussian_sample(
            key, Gaussian(*(jnp.broadcast_to(x, (samples,) + x.shape) for x in state.belief))
        )
        return jax.vmap(self.outcome, (None, 0, None, None))(params, latents, state, action_vec)

    def predictive_log_prob(self, params, key, state: HyperState, action_vec, outcome, samples=16):
        """log p(y | a, phi) of a standardised outcome under the belief mixture."""
        dists = self._outcome_samples(params, key, state, action_vec, samples)
        if self.family.outcome_kind == "bernoulli":
            log_probs = -optax.sigmoid_binary_cross_entropy(dists.mean, outcome)
        else:
            log_probs = gaussian_log_prob(dists, outcome)
        return jax.nn.logsumexp(log_probs) - jnp.log(samples)

    def predictive_moments(self, params, key, state: HyperState, action_vec, samples=16):
        """Mean and std of the standardised outcome under the belief mixture."""
        dists = self._outcome_samples(params, key, state, action_vec, samples)
        if self.family.outcome_kind == "bernoulli":
            p = jnp.mean(jax.nn.sigmoid(dists.mean))
            return p, jnp.sqrt(p * (1.0 - p))
        mean = jnp.mean(dists.mean)
        second = jnp.mean(dists.mean**2 + jnp.exp(2.0 * dists.log_std))
        return mean, jnp.sqrt(jnp.maximum(second - mean**2, 1e-12))
