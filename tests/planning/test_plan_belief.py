"""Belief-SMC on a Beta-Bernoulli bandit with the exact posterior as its belief model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from agents.planning.belief_smc import (
    belief_config,
    belief_smc_policy,
    hyper_state_model,
    root_hyper_state,
)
from agents.planning.smc import action_probs
from tests.planning.plan_toys import BanditState, bayes_optimal_q, beta_bernoulli_belief

BANDIT = beta_bernoulli_belief(2)


def test_exact_posterior_needs_no_nested_correction():
    """Eq. 4.7-4.8: with b_q the exact posterior, b_q(phi) p(h | M) / b_q(phi') is constant
    in M, so the nested weights stay uniform after any imagined step."""
    model = hyper_state_model(BANDIT, temperature=0.1)
    phi = jnp.array([[3.0, 2.0], [1.0, 4.0]])
    root = root_hyper_state(BANDIT, None, jax.random.key(0), BanditState(jnp.int32(3)), phi, 32)
    for arm in (0, 1):
        nxt, reward, _ = model.step(None, jax.random.key(arm + 1), root, jnp.int32(arm))
        np.testing.assert_allclose(jnp.exp(nxt.log_omega), 1 / 32, rtol=1e-3)
        np.testing.assert_allclose(nxt.phi.sum(), phi.sum() + 1)
        # The weights see the reward MEAN of the nested mixture, not the sampled outcome.
        np.testing.assert_allclose(reward, root.latents[:, arm].mean(), rtol=1e-5)


def test_root_policy_prefers_the_bayes_optimal_arm_over_the_myopic_one():
    """Arm 0 ~ Beta(12, 8) (mean 0.6, well known), arm 1 ~ Beta(1, 1) (mean 0.5, unknown):
    over 6 steps exploring arm 1 is Bayes-optimal although arm 0 is the greedy choice."""
    counts, horizon = ((12.0, 8.0), (1.0, 1.0)), 6
    q = bayes_optimal_q(counts, horizon)
    assert q[1] > q[0] and counts[0][0] / sum(counts[0]) > 0.5  # the test's premise
    roots = 64
    phi = jnp.broadcast_to(jnp.array(counts), (roots, 2, 2))
    states = BanditState(jnp.full((roots,), horizon, jnp.int32))
    config = belief_config(64, horizon, greediness=0.1)
    out = belief_smc_policy(
        None, jax.random.key(0), states, phi, belief_model=BANDIT, config=config, num_nested=8
    )
    mass = np.asarray(action_probs(out.root_actions, out.root_probs, 2))
    print(
        f"DP Q {np.round(q, 3)}; belief-SMC root mass {mass.mean(0).round(3)}; "
        f"ESS per step {np.asarray(out.ess).mean(0).round(1)}"
    )
    assert mass[:, 1].mean() > 0.6
    assert (mass[:, 1] > 0.5).mean() > 0.6
    assert out.ess.shape == (roots, horizon) and out.atom_q.shape == (roots, 64)
