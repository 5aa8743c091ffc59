"""Uniform random search: the floor every other agent must beat."""

from __future__ import annotations

import jax
import numpy as np

from agents.base import (
    Agent,
    Belief,
    BeliefSummary,
    PlanningBudget,
    Proposal,
    free_candidates,
)
from agents.space import DesignSpace


class RandomAgent(Agent):
    id = "random"
    description = "uniform sampling of the box, or of the unused pool members"

    def init_belief(self, space: DesignSpace, seed: int) -> Belief:
        return {"x": np.zeros((0, space.frame_dim)), "y": np.zeros((0,))}

    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        return {"x": np.vstack([belief["x"], x[None]]), "y": np.append(belief["y"], y)}

    def propose(
        self,
        space: DesignSpace,
        belief: Belief,
        pending: np.ndarray,
        count: int,
        budget: PlanningBudget,
        key: jax.Array,
        excluded: np.ndarray | None = None,
    ) -> Proposal:
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())
        if space.is_pool:
            free = np.flatnonzero(free_candidates(space, count, excluded))
            index = rng.choice(free, size=count, replace=False)
            return Proposal(space.pool[index], index)
        return Proposal(space.project(rng.uniform(size=(count, space.frame_dim))))

    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        n = len(query)
        return BeliefSummary(len(belief["y"]), 0.0, 0.0, 0.0, np.zeros(n), np.zeros(n))
