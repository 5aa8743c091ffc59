"""The model interface every planner calls, and adapters that build one.

A ``Model`` is a bundle of plain functions over ONE (unbatched) state, in the style of
``mctx``'s ``recurrent_fn``: parameters and PRNG keys are explicit, and the planners ``vmap``
them over particles, atoms and roots. Build a model once and reuse it: the planners take it
as a static (hashed by identity) jit argument, so a fresh closure per call recompiles.

Actions are any fixed-shape array (an int32 scalar for discrete actions, a vector for
continuous ones). A terminal state must be flagged by ``step``; the planners then treat it as
absorbing (no more reward, zero value), so the model itself need not.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from simulators.base import Environment

Params = Any
State = Any
Action = jax.Array

SampleActionsFn = Callable[[Params, jax.Array, State, int], Action]  # -> [num, *action]
LogPriorFn = Callable[[Params, State, Action], jax.Array]  # -> log pi(a|s), scalar
QValueFn = Callable[[Params, jax.Array, State, Action], jax.Array]  # -> Q(s, a), scalar
ValueFn = Callable[[Params, State], jax.Array]  # -> V(s), scalar
StepFn = Callable[[Params, jax.Array, State, Action], tuple[State, jax.Array, jax.Array]]


class Model(NamedTuple):
    """``sample_actions(params, key, state, num) -> [num, *action]`` draws prior atoms;
    ``log_prior(params, state, action)``; ``q_value(params, key, state, action)``;
    ``value(params, state)``; ``step(params, key, state, action) -> (next_state, reward,
    terminal)``. All scalars are float32 (terminal: bool)."""

    sample_actions: SampleActionsFn
    log_prior: LogPriorFn
    q_value: QValueFn
    value: ValueFn
    step: StepFn


def categorical_prior(
    logits_fn: Callable[[Params, State], jax.Array],
) -> tuple[SampleActionsFn, LogPriorFn]:
    """Prior callbacks for discrete actions from ``logits_fn(params, state) -> [A]``."""

    def sample_actions(params, key, state, num):
        return jax.random.categorical(key, logits_fn(params, state), shape=(num,))

    def log_prior(params, state, action):
        return jax.nn.log_softmax(logits_fn(params, state))[action]

    return sample_actions, log_prior


def uniform_box_prior(dim: int) -> tuple[SampleActionsFn, LogPriorFn]:
    """Uniform prior on the unit cube [0, 1]^dim (the agent frame of ``agents.space``)."""

    def sample_actions(params, key, state, num):
        return jax.random.uniform(key, (num, dim))

    def log_prior(params, state, action):
        return jnp.zeros((), jnp.float32)

    return sample_actions, log_prior


def lookahead_q(step: StepFn, value: ValueFn, discount: float = 1.0) -> QValueFn:
    """Q(s, a) = r + discount * (1 - terminal) * V(s') from one model step (exact for a
    deterministic true model and an exact V)."""

    def q_value(params, key, state, action):
        next_state, reward, terminal = step(params, key, state, action)
        return reward + discount * jnp.where(terminal, 0.0, value(params, next_state))

    return q_value


def zero_value(params: Params, state: State) -> jax.Array:
    return jnp.zeros((), jnp.float32)


def environment_model(
    env: Environment,
    num_actions: int,
    value: ValueFn = zero_value,
    discount: float = 1.0,
) -> Model:
    """Plan with a true simulator of ``simulators.base``: ``params`` is the task, the prior
    is uniform over ``num_actions`` discrete actions, Q is a one-step lookahead through the
    simulator, and ``terminal`` is the simulator's ``episode_end``."""

    def step(task, key, state, action):
        next_state, timestep = env.step(key, state, action, task)
        return next_state, timestep.reward.astype(jnp.float32), timestep.episode_end

    sample_actions, log_prior = categorical_prior(
        lambda task, state: jnp.zeros((num_actions,), jnp.float32)
    )
    return Model(sample_actions, log_prior, lookahead_q(step, value, discount), value, step)


def network_model(
    sample_actions: SampleActionsFn,
    log_prior: LogPriorFn,
    value: ValueFn,
    step: StepFn,
    q_value: QValueFn | None = None,
    discount: float = 1.0,
) -> Model:
    """Plan with learned networks whose apply functions the caller supplies (all read the
    same ``params`` pytree). Without a Q head, Q is a one-step lookahead through ``step``."""
    q_value = q_value if q_value is not None else lookahead_q(step, value, discount)
    return Model(sample_actions, log_prior, q_value, value, step)
