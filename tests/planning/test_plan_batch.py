"""Batched, pending-aware proposals: distinct items, pool members never reused, and every
pending and chosen experiment absorbed by the fantasised belief."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from agents.planning.batch import absorb_live, padded_rows, propose_box, propose_pool
from agents.planning.belief_smc import belief_config
from tests.planning.plan_toys import (
    BanditState,
    LinearBelief,
    beta_bernoulli_belief,
    linear_gaussian_belief,
)

DIM, NOISE = 2, 0.3
LINEAR = linear_gaussian_belief(DIM, NOISE)
CONFIG = belief_config(8, 2, greediness=0.0)


def test_box_batch_is_distinct_and_absorbs_pending_items():
    phi = LinearBelief(jnp.zeros(DIM), jnp.eye(DIM))
    pending = jnp.array([[0.9, 0.1], [0.2, 0.8], [0.5, 0.5]])
    mask = jnp.array([True, True, False])  # the last row is padding
    for fill in ("sample", "mean"):
        out = propose_box(
            None,
            jax.random.key(0),
            BanditState(jnp.int32(10)),
            phi,
            pending,
            mask,
            belief_model=LINEAR,
            config=CONFIG,
            count=4,
            fill=fill,
        )
        points = np.asarray(out.actions)
        assert points.shape == (4, DIM) and np.all((points >= 0) & (points <= 1))
        gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)
        assert np.all(gaps[~np.eye(4, dtype=bool)] > 1e-6)
        # The posterior precision does not depend on the imagined outcomes: it must hold
        # exactly the two live pending rows and the four chosen points.
        absorbed = np.concatenate([np.asarray(pending[:2]), points])
        expected = np.eye(DIM) + absorbed.T @ absorbed / NOISE**2
        np.testing.assert_allclose(out.phi.precision, expected, rtol=1e-4)


def test_pool_batch_never_reuses_or_proposes_excluded_members():
    arms = 8
    bandit = beta_bernoulli_belief(arms)
    phi = jnp.ones((arms, 2)).at[3].set(jnp.array([9.0, 1.0]))  # arm 3 looks best
    pool = jnp.arange(arms)
    excluded = jnp.zeros(arms, bool).at[jnp.array([3, 5])].set(True)  # measured / pending
    pending, mask = jnp.array([5, 0]), jnp.array([True, False])
    for seed in range(3):
        out = propose_pool(
            None,
            jax.random.key(seed),
            BanditState(jnp.int32(10)),
            phi,
            pool,
            excluded,
            pending,
            mask,
            belief_model=bandit,
            config=CONFIG,
            count=5,
        )
        index = np.asarray(out.index)
        assert len(set(index.tolist())) == 5
        assert not set(index.tolist()) & {3, 5}
        np.testing.assert_array_equal(out.actions, pool[index])
        # One observation per absorbed experiment: the pending arm 5 and the five chosen.
        np.testing.assert_allclose(out.phi.sum(), phi.sum() + 6)
        np.testing.assert_allclose(out.phi[5].sum(), 3.0)


def test_absorb_live_is_the_loop_over_live_rows_whatever_the_padding():
    def step(carry, item, key):  # order-dependent, key-dependent
        total, count = carry
        return 0.5 * total + item.sum() + jax.random.normal(key), count + 1

    rows = np.arange(6.0, dtype=np.float32).reshape(3, 2)
    key = jax.random.key(7)
    carry = (jnp.float32(1.0), jnp.int32(0))
    expected = carry
    for i, row in enumerate(rows):
        expected = step(expected, jnp.asarray(row), jax.random.fold_in(key, i))
    padded, live = padded_rows(rows)
    assert padded.shape == (4, 2) and live.tolist() == [True, True, True, False]
    longer = np.concatenate([padded, np.full((4, 2), 99.0, np.float32)])
    for items, mask in ((padded, live), (longer, np.concatenate([live, np.zeros(4, bool)]))):
        total, count = jax.jit(absorb_live, static_argnums=0)(step, carry, items, mask, key)
        np.testing.assert_allclose(total, expected[0], rtol=1e-6)
        assert int(count) == 3
    assert padded_rows(rows[:1])[0].shape == (1, 2)
