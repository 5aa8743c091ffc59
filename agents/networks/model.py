"""The belief-agent network: embeddings -> sequence model -> Gaussian belief -> heads.

One flax module bundles every part the training loss, the planner and the hosted agents
need; each part is a method, called with ``net.apply(params, ..., method="name")``.
Unbatched shapes below (``vmap`` adds batch axes):

- ``encode_step(carry, action [A], outcome [], state [S], reset [])`` -> ``(carry, belief)``
  consumes the previous action and its outcome together with the current state (embedded
  apart, then optionally mixed by one MLP, ``mix_widths``) and returns the belief
  ``b_q(M | phi_t)`` used to choose the next action;
- ``encode(carry, actions [T, A], outcomes [T], states [T, S], resets [T])`` is the same over
  a window, resets included, in one scan;
- ``policy(latent [L], state [S])`` -> box ``Gaussian`` (pre-tanh) or categorical logits [A];
- ``value(latent, state)`` -> [], ``outcome(latent, state, action, memory)`` -> ``Gaussian``
  of the outcome y (scalar mean/log_std; ``memory`` is the carry's, ``None`` without one),
  ``next_state(latent, state, action)`` -> ``Gaussian`` [S];
- ``candidate_scores(latent, state, candidates [N, A])`` -> [N] (finite pools).

Actions are unit-cube points [A] for a box (A = D_max, padded) and one-hot vectors [A] for
categorical choices (A = k_max). The carry (``NetCarry``: the sequence model's, and with
``memory`` slots the remembered observations of ``agents.networks.memory``) has no batch
axis; ``initial_carry(config)`` gives the carry of a fresh task.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp

from agents.networks.heads import LOG_STD_MAX, LOG_STD_MIN, MLP, Gaussian, GaussianHead, ScalarHead
from agents.networks.memory import Memory, MemoryAttention, empty_memory, remember, remember_all
from agents.networks.sequence import SEQUENCE_MODELS, Carry

ActionKind = Literal["box", "categorical"]


@dataclass(frozen=True)
class NetworkConfig:
    action_kind: ActionKind
    action_dim: int  # D_max (box) or k_max (categorical)
    state_dim: int
    sequence: Literal["s5", "lstm"] = "s5"
    features: int = 64  # sequence model width
    state_size: int = 32  # S5 complex state per layer
    num_layers: int = 4
    latent_dim: int = 32
    embed_widths: tuple[int, ...] = (128, 64, 32)
    head_widths: tuple[int, ...] = (128, 64, 32)
    # An MLP over the joined embeddings before the sequence model (() = none, the source's
    # layout). The recurrence is linear in its input, so without it the summary of the
    # history is a sum of separate action and outcome terms and cannot count the outcomes
    # of each action (a bandit's per-arm successes).
    mix_widths: tuple[int, ...] = ()
    # Observations the outcome decoder attends over (0: none, the source's layout, where it
    # reads the latent alone); at least the horizon, so a whole task is remembered.
    memory: int = 0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> NetworkConfig:
        data = dict(data)
        for name in ("embed_widths", "head_widths", "mix_widths"):
            if name in data:
                data[name] = tuple(data[name])
        return cls(**data)


def _sequence_model(config: NetworkConfig) -> nn.Module:
    if config.sequence == "s5":
        return SEQUENCE_MODELS["s5"](config.features, config.state_size, config.num_layers)
    return SEQUENCE_MODELS["lstm"](config.features)


class NetCarry(NamedTuple):
    sequence: Carry
    memory: Memory | None  # None without ``NetworkConfig.memory``


def initial_carry(config: NetworkConfig) -> NetCarry:
    memory = empty_memory(config.memory, config.action_dim) if config.memory else None
    return NetCarry(_sequence_model(config).initial_carry(), memory)


def memories(carry: NetCarry, actions, outcomes, resets) -> Any:
    """The memory after each input of a window (leading axis [T]), as ``encode`` builds it;
    ``None`` without one."""
    if carry.memory is None:
        return None
    return remember_all(carry.memory, actions, outcomes, resets)[1]


class BeliefAgentNet(nn.Module):
    config: NetworkConfig

    def setup(self):
        c = self.config
        self.embed_action = MLP(c.embed_widths)
        self.embed_outcome = MLP(c.embed_widths)
        self.embed_state = MLP(c.embed_widths)
        self.mix_inputs = MLP(c.mix_widths)
        self.sequence_model = _sequence_model(c)
        self.belief_head = nn.Dense(2 * c.latent_dim)
        if c.action_kind == "box":
            self.policy_head = GaussianHead(c.action_dim, c.head_widths)
        else:
            self.policy_head = nn.Sequential([MLP(c.head_widths), nn.Dense(c.action_dim)])
        self.value_head = ScalarHead(c.head_widths)
        self.outcome_head = GaussianHead(1, c.head_widths)
        self.state_head = GaussianHead(c.state_dim, c.head_widths)
        self.candidate_head = ScalarHead(c.head_widths)
        if c.memory:
            self.memory_attention = MemoryAttention(c.embed_widths)

    def _inputs(self, action, outcome, state):
        joined = jnp.concatenate(
            [
                self.embed_action(action),
                self.embed_outcome(outcome[..., None]),
                self.embed_state(state),
            ],
            axis=-1,
        )
        return self.mix_inputs(joined)

    def _belief(self, hidden: jax.Array) -> Gaussian:
        mean, log_std = jnp.split(self.belief_head(hidden), 2, axis=-1)
        return Gaussian(mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))

    def encode_step(self, carry: NetCarry, action, outcome, state, reset):
        inputs = self._inputs(action, outcome, state)
        sequence, hidden = self.sequence_model.step(carry.sequence, inputs, reset)
        memory = None if carry.memory is None else remember(carry.memory, action, outcome, reset)
        return NetCarry(sequence, memory), self._belief(hidden)

    def encode(self, carry: NetCarry, actions, outcomes, states, resets):
        inputs = self._inputs(actions, outcomes, states)
        sequence, hidden = self.sequence_model(carry.sequence, inputs, resets)
        memory = carry.memory
        if memory is not None:
            memory = remember_all(memory, actions, outcomes, resets)[0]
        return NetCarry(sequence, memory), self._belief(hidden)

    def _context(self, latent, state):
        return jnp.concatenate([latent, self.embed_state(state)], axis=-1)

    def policy(self, latent, state):
        return self.policy_head(self._context(latent, state))

    def value(self, latent, state):
        return self.value_head(self._context(latent, state))

    def outcome(self, latent, state, action, memory: Memory | None = None) -> Gaussian:
        parts = [self._context(latent, state), self.embed_action(action)]
        if self.config.memory:
            if memory is None:
                raise ValueError("this network's outcome decoder needs the carry's memory")
            parts.append(self.memory_attention(action, memory))
        dist = self.outcome_head(jnp.concatenate(parts, axis=-1))
        return Gaussian(dist.mean[..., 0], dist.log_std[..., 0])

    def next_state(self, latent, state, action) -> Gaussian:
        x = jnp.concatenate([self._context(latent, state), self.embed_action(action)], axis=-1)
        return self.state_head(x)

    def candidate_scores(self, latent, state, candidates):
        context = self._context(latent, state)
        context = jnp.broadcast_to(context, candidates.shape[:-1] + context.shape[-1:])
        return self.candidate_head(jnp.concatenate([context, self.embed_action(candidates)], -1))

    def __call__(self, carry, actions, outcomes, states, resets):
        """Touches every part once (for ``init``); returns the beliefs over the window."""
        carry, belief = self.encode(carry, actions, outcomes, states, resets)
        latent = belief.mean
        self.policy(latent, states)
        self.value(latent, states)
        self.outcome(latent[0], states[0], actions[0], carry.memory)
        self.next_state(latent, states, actions)
        self.candidate_scores(latent[0], states[0], actions)
        return carry, belief


def _init(config: NetworkConfig, key: jax.Array):
    window = 2  # any length: parameter shapes do not depend on it
    actions = jnp.zeros((window, config.action_dim))
    states = jnp.zeros((window, config.state_dim))
    zeros = jnp.zeros((window,))
    return BeliefAgentNet(config).init(
        key, initial_carry(config), actions, zeros, states, zeros.astype(bool)
    )


def init_params(config: NetworkConfig, key: jax.Array):
    """Fresh parameters (one jit-compiled init)."""
    return jax.jit(_init, static_argnums=0)(config, key)


def params_to_bytes(config: NetworkConfig, params) -> bytes:
    """Checkpoint bytes: msgpack of the config (JSON) and the parameters."""
    params = flax.serialization.to_state_dict(params)
    return flax.serialization.msgpack_serialize(
        {"config": json.dumps(config.to_json()), "params": params}
    )


def params_from_bytes(blob: bytes):
    """Inverse of ``params_to_bytes``: ``(config, params)``; needs no network access."""
    state = flax.serialization.msgpack_restore(blob)
    config = NetworkConfig.from_json(json.loads(state["config"]))
    template = jax.eval_shape(functools.partial(_init, config), jax.random.key(0))  # shapes only
    return config, flax.serialization.from_state_dict(template, state["params"])
