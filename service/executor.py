"""The planner executor: the one place the service calls an agent's planner. Later work
adds warm-up, a persistent compilation cache and merging of concurrent requests here."""

from __future__ import annotations

import jax
import numpy as np

from agents.base import Agent, Belief, PlanningBudget, Proposal
from agents.space import DesignSpace


def planning_key(seed: int, version: int) -> jax.Array:
    """A seeded campaign plans reproducibly: the key depends on its seed and version only."""
    key = jax.random.key(seed % 2**32)
    return jax.random.fold_in(jax.random.fold_in(key, seed // 2**32), version)


def plan(
    agent: Agent,
    space: DesignSpace,
    belief: Belief,
    pending: np.ndarray,
    count: int,
    budget: PlanningBudget,
    key: jax.Array,
    excluded: np.ndarray | None,
) -> Proposal:
    """``count`` experiments planned around ``pending`` [P, frame_dim]; for a pool,
    ``excluded`` [N] marks measured and pending candidates."""
    proposal = agent.propose(space, belief, pending, count, budget, key, excluded)
    points = np.asarray(proposal.points, dtype=float)
    if points.shape != (count, space.frame_dim):
        raise RuntimeError(f"agent {agent.id} returned points of shape {points.shape}")
    if not space.is_pool:
        return Proposal(points)
    index = np.asarray(proposal.candidate_index, dtype=int)
    if len(set(index.tolist())) != count or (excluded is not None and excluded[index].any()):
        raise RuntimeError(f"agent {agent.id} proposed a used or repeated pool candidate")
    return Proposal(points, index)
