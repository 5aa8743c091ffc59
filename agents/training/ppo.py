"""Proximal policy optimisation (Schulman et al. 2017): the losses and the training state the
RL² and gridworld baselines share.

Pure functions over time-major arrays ``[T, ...]`` (vmap over the batch). Following the
source (Table 2.1, Table 3.4): full-batch updates, no advantage standardisation, the exact
entropy of the policy's base Gaussian, and a plain squared-error value loss on TD(lambda)
targets computed once from the behaviour values.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class PPOConfig(NamedTuple):
    discount: float = 0.99
    td_lambda: float = 0.9  # source Table 2.1
    clip_epsilon: float = 0.3  # source Tables 3.4 and 4.1
    value_scale: float = 0.5  # c_v
    policy_scale: float = 1.0  # c_pi
    entropy_scale: float = 3e-4  # c_ent for the function environment (source Table 4.1)
    # Table 4.1 scales raw rewards by 10 for its PPO baseline; ours arrive standardised.
    reward_scale: float = 1.0


class TrainState(NamedTuple):
    """What a PPO training run carries from one update to the next."""

    params: Any
    opt_state: Any
    step: jax.Array  # updates done


class PPOLosses(NamedTuple):
    total: jax.Array
    policy: jax.Array
    value: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array


def generalized_advantages(
    rewards: jax.Array,
    values: jax.Array,
    terminal: jax.Array,
    bootstrap: jax.Array,
    discount: float,
    td_lambda: float,
) -> jax.Array:
    """GAE(lambda) advantages [T] from rewards, values and terminal flags [T].

    ``terminal[t]`` ends the task after step t (no bootstrap across it); ``bootstrap`` is
    ``V(s_T)`` for a rollout cut mid-task.
    """
    next_values = jnp.append(values[1:], bootstrap)
    not_done = 1.0 - terminal.astype(values.dtype)
    deltas = rewards + discount * not_done * next_values - values

    def backward(carry, inputs):
        delta, keep = inputs
        advantage = delta + discount * td_lambda * keep * carry
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros((), values.dtype), (deltas, not_done), reverse=True
    )
    return advantages


def ppo_losses(
    log_prob: jax.Array,
    behaviour_log_prob: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    value_targets: jax.Array,
    entropy: jax.Array,
    config: PPOConfig,
) -> PPOLosses:
    """Clipped surrogate + value regression - entropy bonus, averaged over all entries."""
    advantages = jax.lax.stop_gradient(advantages)
    log_ratio = log_prob - behaviour_log_prob
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1.0 - config.clip_epsilon, 1.0 + config.clip_epsilon)
    policy_loss = -jnp.mean(jnp.minimum(ratio * advantages, clipped * advantages))
    value_loss = 0.5 * jnp.mean(jnp.square(values - jax.lax.stop_gradient(value_targets)))
    mean_entropy = jnp.mean(entropy)
    total = (
        config.policy_scale * policy_loss
        + config.value_scale * value_loss
        - config.entropy_scale * mean_entropy
    )
    return PPOLosses(
        total=total,
        policy=policy_loss,
        value=value_loss,
        entropy=mean_entropy,
        approx_kl=jnp.mean((ratio - 1.0) - log_ratio),  # k3 estimator, >= 0
        clip_fraction=jnp.mean(jnp.abs(ratio - 1.0) > config.clip_epsilon),
    )
