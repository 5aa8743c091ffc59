"""Bootstrapped SMC (source Alg. 1) and TRT-SMC (source Alg. 2) in one forward pass.

One particle filter runs K particles for ``depth`` steps from a root state. Every TRT-SMC
component is a flag of ``SMCConfig``, so ``bootstrap_config`` (all off) is Alg. 1 and
``trt_config`` (all on) is Alg. 2:

- ``greediness > 0``: the trust-region twisted proposal over ``num_atoms`` prior atoms;
- ``revived``: resampling copies each ancestor's last non-terminal (reference) state;
- ``message_passing``: the root policy weights root atoms by exp(Qhat_j) instead of the
  Dirac mixture of surviving ancestors (Eq. 3.6);
- ``value_mix``: the value target mixes V(root) with the Retrace(lambda) estimate.

The weight of a particle follows ALGORITHMS.md section 3, with the temperature tau:
``log w += log pi/q + (r + discount * V(s') - V(s)) / tau``.
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from agents.planning.model import Model, Params, State

Resampling = Literal["multinomial", "systematic"]


class SMCConfig(NamedTuple):
    """Static planner settings (hashable: changing one recompiles)."""

    num_particles: int = 16
    depth: int = 4
    resampling_period: int = 1
    resampling: Resampling = "multinomial"
    temperature: float = 0.1
    discount: float = 1.0
    num_atoms: int = 30
    greediness: float = 0.0  # alpha of the trust region; 0 samples the prior
    revived: bool = False
    message_passing: bool = False
    retrace_lambda: float = 0.95
    value_mix: float = 0.0  # sigma: weight of V(root) in the value target
    bisection_steps: int = 40


def bootstrap_config(num_particles: int, depth: int, **overrides) -> SMCConfig:
    """Alg. 1: prior proposal, plain resampling, Dirac-mixture root estimate."""
    return SMCConfig(num_particles=num_particles, depth=depth, **overrides)


def trt_config(num_particles: int, depth: int, **overrides) -> SMCConfig:
    """Alg. 2 with the source's main-result settings (Tables 3.6-3.7)."""
    settings = dict(greediness=0.1, revived=True, message_passing=True, value_mix=0.5)
    return SMCConfig(num_particles=num_particles, depth=depth, **(settings | overrides))


class PerDepth(NamedTuple):
    dirac: jax.Array  # [depth, K] Dirac mixture of the surviving ancestors (Eq. 3.6)
    message_passing: jax.Array  # [depth, K] softmax of the accumulated Qhat


class PlannerOutput(NamedTuple):
    """What a planner returns for one root (a leading batch axis when batched)."""

    root_actions: jax.Array  # [K, *action] the root atom of each root ancestor
    root_probs: jax.Array  # [K] estimated improved policy over the root atoms
    probs_by_depth: PerDepth  # both root estimates had the search stopped after each step
    atom_q: jax.Array  # [K] per-atom Q estimate: V(root) + tau * (Qhat_j - log pi/q_j)
    root_value: jax.Array  # [] soft value: V(root) + tau * log mean_j exp(Qhat_j)
    value_target: jax.Array  # [] sigma * V(root) + (1 - sigma) * Retrace(lambda) value
    ess: jax.Array  # [depth] effective sample size after each step, before resampling
    terminal_fraction: jax.Array  # [depth] fraction of particles in a terminal state after
    # each step (after resampling on resampling steps)


class _Particles(NamedTuple):
    state: State  # [K, ...]
    reference: State  # [K, ...] last non-terminal state (revived resampling)
    done: jax.Array  # [K] bool, in an absorbing terminal state
    ancestor: jax.Array  # [K] int32 root ancestor J
    log_weight: jax.Array  # [K]
    retrace: jax.Array  # [K] accumulated Retrace correction along the particle's path
    trace: jax.Array  # [K] Retrace eligibility


def trust_region_log_probs(q: jax.Array, greediness: float, steps: int = 40) -> jax.Array:
    """log q_beta over B atoms, q_beta ∝ exp(beta * Q), with KL(q_beta || uniform) equal to
    ``greediness * KL(greedy || uniform)`` (source Eq. 3.7, App. 3.B.5).

    KL grows monotonically with beta, so a fixed-iteration bisection on the sign of the
    residual finds the zero of Eq. 3.11's squared residual. Q is rescaled to [-1, 0] first
    (this leaves q_beta's family unchanged and keeps the log-beta bracket fixed).
    """
    num_atoms = q.shape[-1]
    spread = jnp.max(q) - jnp.min(q)
    z = (q - jnp.max(q)) / jnp.where(spread > 0, spread, 1.0)
    num_greedy = jnp.sum(z == 0.0)
    budget = greediness * (jnp.log(num_atoms) - jnp.log(num_greedy))

    def kl_to_uniform(log_beta):
        log_p = jax.nn.log_softmax(jnp.exp(log_beta) * z)
        return jnp.sum(jnp.exp(log_p) * log_p) + jnp.log(num_atoms)

    def bisect(_, bracket):
        low, high = bracket
        mid = 0.5 * (low + high)
        too_greedy = kl_to_uniform(mid) > budget
        return jnp.where(too_greedy, low, mid), jnp.where(too_greedy, mid, high)

    low, high = jax.lax.fori_loop(0, steps, bisect, (jnp.float32(-10.0), jnp.float32(12.0)))
    beta = jnp.where((greediness > 0) & (spread > 0), jnp.exp(0.5 * (low + high)), 0.0)
    return jax.nn.log_softmax(beta * z)


def resample(key: jax.Array, log_weights: jax.Array, method: Resampling) -> jax.Array:
    """K ancestor indices drawn by the normalised weights."""
    num = log_weights.shape[0]
    if method == "multinomial":
        return jax.random.categorical(key, log_weights, shape=(num,))
    cdf = jnp.cumsum(jax.nn.softmax(log_weights))
    grid = (jax.random.uniform(key) + jnp.arange(num)) / num
    return jnp.minimum(jnp.searchsorted(cdf, grid), num - 1)


def _propose(model: Model, config: SMCConfig, params: Params, key: jax.Array, state: State):
    """One action and its log pi/q at one particle."""
    if config.greediness <= 0.0:
        return model.sample_actions(params, key, state, 1)[0], jnp.float32(0.0)
    keys = jax.random.split(key, config.num_atoms + 2)
    atoms = model.sample_actions(params, keys[0], state, config.num_atoms)
    q = jax.vmap(model.q_value, (None, 0, None, 0))(params, keys[2:], state, atoms)
    log_q = trust_region_log_probs(q, config.greediness, config.bisection_steps)
    pick = jax.random.categorical(keys[1], log_q)
    return atoms[pick], -jnp.log(config.num_atoms) - log_q[pick]


def _where(mask: jax.Array, on_true: State, on_false: State) -> State:
    """Per-particle select over a batched pytree."""

    def select(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(select, on_true, on_false)


def _gather(tree: State, index: jax.Array) -> State:
    return jax.tree.map(lambda x: x[index], tree)


def run_smc(
    params: Params, key: jax.Array, root_state: State, *, model: Model, config: SMCConfig
) -> PlannerOutput:
    """Plan from one root state (pure; jit or vmap it, or call ``smc_policy``)."""
    num, tau = config.num_particles, config.temperature
    batched_value = jax.vmap(model.value, (None, 0))
    propose = functools.partial(_propose, model, config, params)

    def advance(particles: _Particles, step_key: jax.Array, t: jax.Array):
        keys = jax.random.split(step_key, (3, num))  # one PRNG call: propose, model, resample
        actions, log_ratio = jax.vmap(propose)(keys[0], particles.state)
        stepped, reward, terminal = jax.vmap(model.step, (None, 0, 0, 0))(
            params, keys[1], particles.state, actions
        )
        # Absorbing terminal states: frozen, no reward, no value, no weight change.
        done = particles.done
        next_state = _where(done, particles.state, stepped)
        reward = jnp.where(done, 0.0, reward)
        log_ratio = jnp.where(done, 0.0, log_ratio)
        terminal = done | terminal
        value = jnp.where(done, 0.0, batched_value(params, particles.state))
        value_next = jnp.where(terminal, 0.0, batched_value(params, next_state))
        td_error = reward + config.discount * value_next - value
        log_increment = log_ratio + td_error / tau

        # Message passing: average the increment over each root ancestor's descendants.
        members = jax.nn.one_hot(particles.ancestor, num, dtype=jnp.float32)  # [i, j]
        count = members.sum(axis=0)
        log_mean = jax.nn.logsumexp(log_increment[:, None], axis=0, b=members) - jnp.log(
            jnp.maximum(count, 1.0)
        )
        q_increment = jnp.where(count > 0, log_mean, 0.0)

        trace = particles.trace * jnp.minimum(1.0, jnp.exp(log_ratio))
        retrace = particles.retrace + trace * td_error
        trace = trace * config.retrace_lambda * config.discount * (1.0 - terminal)
        log_weight = particles.log_weight + log_increment
        reference = _where(terminal, particles.reference, next_state)
        moved = _Particles(
            next_state, reference, terminal, particles.ancestor, log_weight, retrace, trace
        )
        normalised = jax.nn.softmax(log_weight)
        ess = 1.0 / jnp.sum(normalised**2)

        index = resample(keys[2, 0], log_weight, config.resampling)
        source = reference if config.revived else next_state
        resampled_state = _gather(source, index)
        resampled = _Particles(
            resampled_state,
            resampled_state if config.revived else _gather(reference, index),
            jnp.zeros_like(terminal) if config.revived else terminal[index],
            particles.ancestor[index],
            jnp.zeros_like(log_weight),
            retrace[index],
            trace[index],
        )
        do_resample = (t + 1) % config.resampling_period == 0
        particles = jax.tree.map(lambda a, b: jnp.where(do_resample, a, b), resampled, moved)
        survivors = jax.nn.one_hot(particles.ancestor, num, dtype=jnp.float32)
        ancestor_probs = jax.nn.softmax(particles.log_weight) @ survivors
        diagnostics = (q_increment, ancestor_probs, ess, particles.done.mean())
        return particles, actions, log_ratio, diagnostics

    root_states = jax.tree.map(lambda x: jnp.broadcast_to(x, (num,) + jnp.shape(x)), root_state)
    zeros = jnp.zeros((num,), jnp.float32)
    particles = _Particles(
        root_states,
        root_states,
        jnp.zeros((num,), bool),
        jnp.arange(num, dtype=jnp.int32),
        zeros,
        zeros,
        jnp.ones((num,), jnp.float32),
    )
    action_shape = jax.eval_shape(propose, key, root_state)[0]
    root_atoms = (
        jnp.zeros((num,) + action_shape.shape, action_shape.dtype),
        jnp.zeros((num,), jnp.float32),
    )

    def scan_step(carry, inputs):
        particles, root_atoms = carry
        step_key, t = inputs
        particles, actions, log_ratio, diagnostics = advance(particles, step_key, t)
        root_atoms = jax.tree.map(
            lambda a, b: jnp.where(t == 0, a, b), (actions, log_ratio), root_atoms
        )
        return (particles, root_atoms), diagnostics

    steps = (jax.random.split(key, config.depth), jnp.arange(config.depth))
    (particles, (root_actions, root_log_ratio)), diagnostics = jax.lax.scan(
        scan_step, (particles, root_atoms), steps
    )
    q_increments, ancestor_probs, ess, terminal_fraction = diagnostics
    q_by_depth = jnp.cumsum(q_increments, axis=0)
    q_hat = q_by_depth[-1]

    message_probs = jax.nn.softmax(q_by_depth)
    root_probs = message_probs[-1] if config.message_passing else ancestor_probs[-1]
    root_value_prior = model.value(params, root_state)
    retrace_value = root_value_prior + jnp.sum(
        jax.nn.softmax(particles.log_weight) * particles.retrace
    )
    return PlannerOutput(
        root_actions=root_actions,
        root_probs=root_probs,
        probs_by_depth=PerDepth(ancestor_probs, message_probs),
        atom_q=root_value_prior + tau * (q_hat - root_log_ratio),
        root_value=root_value_prior + tau * (jax.nn.logsumexp(q_hat) - jnp.log(num)),
        value_target=config.value_mix * root_value_prior + (1 - config.value_mix) * retrace_value,
        ess=ess,
        terminal_fraction=terminal_fraction,
    )


@functools.partial(jax.jit, static_argnames=("model", "config", "params_batched"))
def smc_policy(
    params: Params,
    key: jax.Array,
    root_states: State,
    *,
    model: Model,
    config: SMCConfig,
    params_batched: bool = False,
) -> PlannerOutput:
    """Plan from a batch of roots ``[R, ...]`` in one call. ``params`` is shared by all
    roots unless ``params_batched`` (e.g. one true-model task per root)."""
    batch = jax.tree.leaves(root_states)[0].shape[0]
    plan = functools.partial(run_smc, model=model, config=config)
    in_axes = (0 if params_batched else None, 0, 0)
    return jax.vmap(plan, in_axes)(params, jax.random.split(key, batch), root_states)


def action_probs(actions: jax.Array, probs: jax.Array, num_actions: int) -> jax.Array:
    """Project root atoms ``[..., K]`` with probabilities ``[..., K]`` onto discrete actions
    ``[..., num_actions]`` (atoms that repeat an action add up)."""
    return jnp.einsum("...k,...ka->...a", probs, jax.nn.one_hot(actions, num_actions))
