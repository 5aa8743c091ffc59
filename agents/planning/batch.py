"""Batched, pending-aware proposals (ALGORITHMS.md section 5).

Experiments already running (``pending``, padded to a fixed count with a mask) and the earlier
items of the same batch are fantasised: the belief absorbs an imagined outcome, drawn from
its own predictive (``fill="sample"``) or set to the predictive mean (``fill="mean"``, the
"believer"), before the next item is planned with belief-SMC. Two action spaces:

- a continuous box: the item is the heaviest root atom not equal to an earlier item;
- a finite candidate pool: actions are pool indices, the prior over the unused members is the
  policy density at those members (excluded, pending and chosen members get probability 0).
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from agents.planning.belief_smc import Belief, BeliefModel, run_belief_smc
from agents.planning.model import Params, State
from agents.planning.smc import SMCConfig

Fill = Literal["sample", "mean"]


class BatchProposal(NamedTuple):
    actions: jax.Array  # [count, *action] design points (pool: the chosen members' points)
    index: jax.Array  # [count] int32 pool indices (-1 for a continuous box)
    root_value: jax.Array  # [count] planner value of each item given the earlier ones
    state: State  # the fantasised state after all items
    phi: Belief  # the fantasised belief after all items


def fantasise(
    params: Params,
    key: jax.Array,
    belief_model: BeliefModel,
    state: State,
    phi: Belief,
    action: jax.Array,
    fill: Fill,
    num_nested: int = 16,
) -> tuple[State, Belief]:
    """Advance (s, phi) by one experiment whose outcome is imagined."""
    latent_key, obs_key = jax.random.split(key)
    latents = belief_model.sample_latent(params, latent_key, phi, num_nested)
    if fill == "mean":
        observations = jax.vmap(lambda m: belief_model.observation_mean(params, state, action, m))(
            latents
        )
        observation = jax.tree.map(lambda x: x.mean(axis=0), observations)
    else:
        latent = jax.tree.map(lambda x: x[0], latents)
        observation = belief_model.sample_observation(params, obs_key, state, action, latent)
    next_state, _ = belief_model.transition(params, state, action, observation)
    return next_state, belief_model.update(params, phi, state, action, observation)


def absorb_live(step, carry, items: jax.Array, live: jax.Array, key: jax.Array):
    """``carry`` after ``step(carry, item, key_i)`` for every row of ``items`` [P, ...] with
    ``live`` set, in order, as one scan; the others (padding) leave it unchanged. Row i's
    key is ``fold_in(key, i)``, so padding ``items`` to a longer length changes nothing."""

    def body(carry, inputs):
        index, item, alive = inputs
        advanced = step(carry, item, jax.random.fold_in(key, index))
        return jax.tree.map(lambda new, old: jnp.where(alive, new, old), advanced, carry), None

    indices = jnp.arange(live.shape[0])
    return jax.lax.scan(body, carry, (indices, items, live))[0]


def padded_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``rows`` [P, ...] padded with zeros to the next power of two, and the live mask: a
    scan over them compiles for a few lengths only, however many experiments are pending."""
    size = 1 << max(len(rows) - 1, 0).bit_length()
    padded = np.zeros((size, *rows.shape[1:]), rows.dtype)
    padded[: len(rows)] = rows
    return padded, np.arange(size) < len(rows)


def _fantasise_pending(params, key, belief_model, state, phi, pending, pending_mask, fill):
    def absorb(carry, action, item_key):
        return fantasise(params, item_key, belief_model, *carry, action, fill)

    return absorb_live(absorb, (state, phi), pending, pending_mask, key)


@functools.partial(
    jax.jit, static_argnames=("belief_model", "config", "count", "num_nested", "fill")
)
def propose_box(
    params: Params,
    key: jax.Array,
    state: State,
    phi: Belief,
    pending: jax.Array,
    pending_mask: jax.Array,
    *,
    belief_model: BeliefModel,
    config: SMCConfig,
    count: int,
    num_nested: int = 8,
    fill: Fill = "sample",
) -> BatchProposal:
    """``count`` distinct points of a continuous box given ``pending [P, D]`` (rows with
    ``pending_mask [P]`` False are padding)."""
    pending_key, batch_key = jax.random.split(key)
    state, phi = _fantasise_pending(
        params, pending_key, belief_model, state, phi, pending, pending_mask, fill
    )
    dim = pending.shape[-1]

    def next_item(carry, inputs):
        state, phi, chosen = carry
        item_key, slot = inputs
        plan_key, fill_key = jax.random.split(item_key)
        out = run_belief_smc(
            params,
            plan_key,
            state,
            phi,
            belief_model=belief_model,
            config=config,
            num_nested=num_nested,
        )
        earlier = jnp.arange(count) < slot
        same = jnp.all(jnp.abs(out.root_actions[:, None] - chosen[None]) <= 1e-6, axis=-1)
        repeated = jnp.any(same & earlier[None], axis=1)
        action = out.root_actions[jnp.argmax(jnp.where(repeated, -1.0, out.root_probs))]
        state, phi = fantasise(params, fill_key, belief_model, state, phi, action, fill)
        return (state, phi, chosen.at[slot].set(action)), (action, out.root_value)

    chosen = jnp.zeros((count, dim), pending.dtype)
    slots = (jax.random.split(batch_key, count), jnp.arange(count))
    (state, phi, _), (actions, values) = jax.lax.scan(next_item, (state, phi, chosen), slots)
    return BatchProposal(actions, jnp.full((count,), -1, jnp.int32), values, state, phi)


class PoolState(NamedTuple):
    state: State
    used: jax.Array  # [N] bool: measured, pending, or chosen (in the batch or in imagination)


def pool_belief_model(belief_model: BeliefModel) -> BeliefModel:
    """The same belief over pool indices: ``params`` becomes ``(params, pool [N, D])``, the
    state ``PoolState``, and the prior over unused members is their policy density."""
    bm = belief_model

    def logits(params, pool_state, latent):
        inner, pool = params
        density = jax.vmap(lambda x: bm.log_prior(inner, pool_state.state, latent, x))(pool)
        return jnp.where(pool_state.used, -jnp.inf, density)

    def sample_actions(params, key, pool_state, latent, num):
        return jax.random.categorical(key, logits(params, pool_state, latent), shape=(num,))

    def log_prior(params, pool_state, latent, index):
        return jax.nn.log_softmax(logits(params, pool_state, latent))[index]

    def transition(params, pool_state, index, observation):
        inner, pool = params
        next_state, terminal = bm.transition(inner, pool_state.state, pool[index], observation)
        return PoolState(next_state, pool_state.used.at[index].set(True)), terminal

    def on_point(fn):
        """Lift ``fn(params, state, action, *rest)`` from points to indices."""

        def lifted(params, pool_state, index, *rest):
            inner, pool = params
            return fn(inner, pool_state.state, pool[index], *rest)

        return lifted

    def on_point_after_latent(fn):
        def lifted(params, pool_state, latent, index):
            inner, pool = params
            return fn(inner, pool_state.state, latent, pool[index])

        return lifted

    def update(params, phi, pool_state, index, observation):
        inner, pool = params
        return bm.update(inner, phi, pool_state.state, pool[index], observation)

    def sample_observation(params, key, pool_state, index, latent):
        inner, pool = params
        return bm.sample_observation(inner, key, pool_state.state, pool[index], latent)

    return BeliefModel(
        update=update,
        sample_latent=lambda params, key, phi, num: bm.sample_latent(params[0], key, phi, num),
        log_density=lambda params, phi, latent: bm.log_density(params[0], phi, latent),
        sample_observation=sample_observation,
        observation_mean=on_point(bm.observation_mean),
        log_likelihood=on_point(bm.log_likelihood),
        transition=transition,
        reward_mean=on_point(bm.reward_mean),
        sample_actions=sample_actions,
        log_prior=log_prior,
        q_value=on_point_after_latent(bm.q_value),
        value=lambda params, pool_state, latent: bm.value(params[0], pool_state.state, latent),
    )


@functools.partial(
    jax.jit, static_argnames=("belief_model", "config", "count", "num_nested", "fill")
)
def propose_pool(
    params: Params,
    key: jax.Array,
    state: State,
    phi: Belief,
    pool: jax.Array,
    excluded: jax.Array,
    pending: jax.Array,
    pending_mask: jax.Array,
    *,
    belief_model: BeliefModel,
    config: SMCConfig,
    count: int,
    num_nested: int = 8,
    fill: Fill = "sample",
) -> BatchProposal:
    """``count`` distinct unused members of ``pool [N, D]``; ``excluded [N]`` marks measured
    and pending members (never proposed); ``pending [P, D]`` with ``pending_mask [P]`` are
    fantasised first. Needs at least ``count`` members not excluded."""
    pending_key, batch_key = jax.random.split(key)
    state, phi = _fantasise_pending(
        params, pending_key, belief_model, state, phi, pending, pending_mask, fill
    )
    over_pool = pool_belief_model(belief_model)

    def next_item(carry, item_key):
        state, phi, used = carry
        plan_key, fill_key = jax.random.split(item_key)
        out = run_belief_smc(
            (params, pool),
            plan_key,
            PoolState(state, used),
            phi,
            belief_model=over_pool,
            config=config,
            num_nested=num_nested,
        )
        # Root atoms are unused members; mass on the same member is summed.
        mass = jnp.zeros(pool.shape[0]).at[out.root_actions].add(out.root_probs)
        index = jnp.argmax(jnp.where(used, -1.0, mass))
        state, phi = fantasise(params, fill_key, belief_model, state, phi, pool[index], fill)
        return (state, phi, used.at[index].set(True)), (index, out.root_value)

    keys = jax.random.split(batch_key, count)
    (state, phi, _), (index, values) = jax.lax.scan(next_item, (state, phi, excluded), keys)
    return BatchProposal(pool[index], index.astype(jnp.int32), values, state, phi)
