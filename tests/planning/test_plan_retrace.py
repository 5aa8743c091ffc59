"""The jitted planners compile once per shape: a second call with new values but the same
shapes reuses the compiled function."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from agents.planning.belief_smc import belief_config, belief_smc_policy
from agents.planning.model import Model
from agents.planning.smc import smc_policy, trt_config
from tests.planning.plan_toys import BanditState, beta_bernoulli_belief, constant_model


def counting(model: Model, traces: list) -> Model:
    """The same model whose value function records every time JAX traces it."""

    def value(params, state):
        traces.append(1)
        return model.value(params, state)

    return model._replace(value=value)


def test_smc_policy_does_not_recompile():
    traces = []
    model = counting(constant_model(4, rewards=jnp.arange(4.0)), traces)
    config = trt_config(4, 3)
    smc_policy(None, jax.random.key(0), jnp.zeros(5), model=model, config=config)
    traced, cached = len(traces), smc_policy._cache_size()
    assert traced > 0
    out = smc_policy(None, jax.random.key(1), jnp.ones(5), model=model, config=config)
    assert len(traces) == traced and smc_policy._cache_size() == cached
    smc_policy(None, jax.random.key(1), jnp.ones(6), model=model, config=config)
    assert len(traces) > traced  # a new shape does retrace: the counter can fail
    assert out.root_probs.shape == (5, 4)


def test_belief_smc_policy_does_not_recompile():
    bandit = beta_bernoulli_belief(2)
    config = belief_config(4, 2, greediness=0.0)
    states = BanditState(jnp.full((3,), 2, jnp.int32))
    phi = jnp.ones((3, 2, 2))
    belief_smc_policy(None, jax.random.key(0), states, phi, belief_model=bandit, config=config)
    cached = belief_smc_policy._cache_size()
    belief_smc_policy(None, jax.random.key(1), states, phi * 2, belief_model=bandit, config=config)
    assert belief_smc_policy._cache_size() == cached
