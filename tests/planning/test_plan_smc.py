"""Bootstrapped SMC and TRT-SMC on models with known answers (source Ch. 3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.planning.smc import (
    action_probs,
    bootstrap_config,
    resample,
    smc_policy,
    trt_config,
    trust_region_log_probs,
)
from tests.planning.plan_toys import constant_model

NUM_ACTIONS = 4
SEEDS = 256


def kl(p, q):
    """KL(p || q) along the last axis, 0 log 0 = 0."""
    p = np.asarray(p, np.float64)
    return np.sum(np.where(p > 0, p * (np.log(np.maximum(p, 1e-300)) - np.log(q)), 0.0), -1)


def constant_roots(num):
    return jnp.zeros((num,), jnp.float32)


ZERO_REWARD = constant_model(NUM_ACTIONS)


DEPTHS = (1, 2, 4, 8, 16)


def degeneracy(particles: int, seeds: int = SEEDS) -> tuple[np.ndarray, np.ndarray]:
    """Mean KL(root estimate || prior) at each depth of DEPTHS for the Dirac and the
    message-passing estimates on the zero-reward model. A depth-16 search stopped after m
    steps is exactly a depth-m search, so one run gives every depth."""
    config = bootstrap_config(particles, max(DEPTHS), message_passing=True)
    out = smc_policy(
        None, jax.random.key(particles), constant_roots(seeds), model=ZERO_REWARD, config=config
    )
    uniform = np.full(NUM_ACTIONS, 1 / NUM_ACTIONS)
    rows = np.array(DEPTHS) - 1
    curves = []
    for probs in out.probs_by_depth:  # [R, depth, K]
        projected = action_probs(out.root_actions[:, None], probs[:, rows], NUM_ACTIONS)
        curves.append(kl(projected, uniform).mean(axis=0))
    return curves[0], curves[1]


@pytest.mark.parametrize("particles", [4, 16])
def test_message_passing_does_not_degenerate_with_depth(particles):
    """Source Fig. 3.1: zero reward everywhere, so the target is the (uniform) prior."""
    dirac, message = degeneracy(particles)
    print(f"K={particles} KL dirac {np.round(dirac, 3)} message-passing {np.round(message, 3)}")
    # Zero increments: the message-passing estimate keeps exactly its depth-1 value (the
    # finite-K sampling error of the root atoms).
    np.testing.assert_allclose(message, message[0], rtol=1e-5)
    # Resampling with equal weights still drifts the ancestry onto fewer atoms.
    assert dirac[-1] > dirac[0] + 0.3
    assert dirac[-1] > message[-1] + 0.3
    assert np.all(np.diff(dirac) > -0.02)


def test_one_step_estimate_approaches_the_tilted_prior():
    """m = 1 with exact Q: the root estimate -> pi exp(Q / tau) as K grows, for the plain
    prior proposal and for the twisted one (whose pi/q factor must be right)."""
    logits = jnp.log(jnp.array([0.4, 0.3, 0.2, 0.1]))
    rewards = jnp.array([0.0, 0.2, 0.4, 0.6])
    tau = 0.25
    target = np.asarray(jax.nn.softmax(logits + rewards / tau))
    model = constant_model(NUM_ACTIONS, logits, rewards, terminal=True)
    for greediness in (0.0, 0.5):
        errors = []
        for particles in (8, 512):
            config = trt_config(particles, 1, temperature=tau, greediness=greediness, num_atoms=16)
            out = smc_policy(
                None, jax.random.key(particles), constant_roots(64), model=model, config=config
            )
            estimate = np.asarray(action_probs(out.root_actions, out.root_probs, NUM_ACTIONS))
            errors.append(kl(target, np.maximum(estimate, 1e-12)).mean())
        print(f"greediness {greediness}: KL(target || estimate) {np.round(errors, 4)}")
        assert errors[1] < errors[0] / 4
        assert errors[1] < 0.02  # the twisted proposal adds IS variance at the tails


def test_bisection_hits_the_trust_region():
    num_atoms = 30
    q = jax.random.normal(jax.random.key(0), (200, num_atoms)) * jnp.exp(
        jax.random.normal(jax.random.key(1), (200, 1))
    )
    solve = jax.jit(jax.vmap(trust_region_log_probs, (0, None)))
    for alpha in (0.05, 0.2, 0.5, 0.8):
        log_p = solve(q, alpha)
        divergence = jnp.sum(jnp.exp(log_p) * log_p, -1) + jnp.log(num_atoms)
        np.testing.assert_allclose(divergence, alpha * np.log(num_atoms), atol=1e-3)
    np.testing.assert_allclose(jnp.exp(solve(q, 0.0)), 1 / num_atoms, atol=1e-6)
    near_greedy = jnp.exp(solve(q, 0.999))
    greedy_mass = jnp.take_along_axis(near_greedy, jnp.argmax(q, -1)[:, None], -1)
    assert float(greedy_mass.min()) > 0.9


def test_bisection_with_tied_atoms_stays_below_the_greedy_bound():
    """Discrete actions bootstrapped with replacement tie atoms: the greedy policy is then
    uniform over the tied best atoms, and alpha = 1 must reach exactly that."""
    q = jnp.array([1.0, 1.0, 0.0, 0.5, 1.0, 0.0])
    log_p = trust_region_log_probs(q, 1.0)
    np.testing.assert_allclose(jnp.exp(log_p), jnp.where(q == 1.0, 1 / 3, 0.0), atol=1e-4)


@pytest.mark.parametrize("method", ["multinomial", "systematic"])
def test_resampling_follows_the_weights(method):
    weights = jnp.array([0.5, 0.25, 0.125, 0.125])
    keys = jax.random.split(jax.random.key(3), 2000)
    index = jax.vmap(lambda k: resample(k, jnp.log(weights), method))(keys)
    counts = np.bincount(np.asarray(index).ravel(), minlength=4) / index.size
    np.testing.assert_allclose(counts, weights, atol=0.02)
    if method == "systematic":  # each copy count is floor or ceil of K * w
        per_draw = jax.vmap(lambda i: jnp.bincount(i, length=4))(index)
        assert np.all(np.abs(np.asarray(per_draw) - 4 * np.asarray(weights)) < 1)
