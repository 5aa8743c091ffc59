"""BoTorch agents for side-by-side benchmarks (the optional ``bench`` extra: torch + botorch).

``botorch-logei``: ``SingleTaskGP`` (BoTorch's defaults: outcome standardisation, RBF ARD
kernel with its dimension-scaled priors) fitted by ``fit_gpytorch_mll``, then
``qLogExpectedImprovement`` maximised by ``optimize_acqf`` with 8 restarts and 256 raw
samples. ``botorch-ucb``: the same model with ``UpperConfidenceBound(beta=2)`` (``qUCB`` when
pending experiments or a batch are involved). The first 2 experiments of a campaign are
scrambled Sobol points seeded by the campaign seed. Pools enumerate their free members.

Importing this module needs torch and botorch; the harness registers these agents only when
the import succeeds, so nothing else depends on the extra.
"""

from __future__ import annotations

import warnings
from abc import abstractmethod
from collections.abc import Callable
from typing import ClassVar

import jax
import numpy as np
import torch
from botorch.acquisition import AcquisitionFunction, UpperConfidenceBound, qUpperConfidenceBound
from botorch.acquisition.logei import qLogExpectedImprovement
from botorch.exceptions.warnings import BotorchWarning
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.optim import optimize_acqf
from gpytorch.mlls import ExactMarginalLogLikelihood

from agents.base import Agent, Belief, BeliefSummary, PlanningBudget, Proposal
from agents.space import DesignSpace

INITIAL_DESIGN, RESTARTS, RAW_SAMPLES, UCB_BETA = 2, 8, 256, 2.0
DTYPE = torch.float64

# Models of a few dozen points gain nothing from intra-op threads, and on shared cores the
# threads' contention made one proposal ~15x slower (20 s instead of 1.3 s, measured here).
torch.set_num_threads(1)


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(array, float), dtype=DTYPE)


def _torch_seed(key: jax.Array) -> int:
    return int(np.asarray(jax.random.randint(key, (), 0, 2**31 - 1)))


def _fit(belief: Belief) -> SingleTaskGP:
    x, y = _tensor(belief["x"]), _tensor(belief["y"])[:, None]
    model = SingleTaskGP(x, y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BotorchWarning)  # e.g. "data not standardised"
        fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    return model


class BoTorchAgent(Agent):
    """Shared belief, Sobol start, fitting and search; subclasses build the acquisition."""

    design_spaces = "any box, integer, categorical, pool"
    acquisition_name: ClassVar[str]

    def init_belief(self, space: DesignSpace, seed: int) -> Belief:
        return {"x": np.zeros((0, space.frame_dim)), "y": np.zeros((0,)), "seed": np.array(seed)}

    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        return {
            "x": np.vstack([belief["x"], np.asarray(x, float)[None]]),
            "y": np.append(belief["y"], float(y)),
            "seed": belief["seed"],
        }

    @abstractmethod
    def acquisition(
        self, model: SingleTaskGP, best: float, pending: torch.Tensor | None, count: int
    ) -> AcquisitionFunction:
        """The acquisition to maximise given the fitted model and the best outcome so far."""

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
        pending = np.asarray(pending, float).reshape(-1, space.frame_dim)
        free = None
        if space.is_pool:
            free = np.ones(len(space.pool), bool) if excluded is None else ~np.asarray(excluded)
            if free.sum() < count:
                raise ValueError(
                    f"only {int(free.sum())} unused candidates left, {count} requested"
                )
        n = len(belief["y"])
        if n < INITIAL_DESIGN:
            engine = torch.quasirandom.SobolEngine(
                space.frame_dim, scramble=True, seed=int(belief["seed"])
            )
            start = n + len(pending)
            points = space.project(engine.draw(start + count, dtype=DTYPE)[start:].numpy())
            return self._in_pool(space, points, free) if free is not None else Proposal(points)
        with torch.random.fork_rng():
            torch.manual_seed(_torch_seed(key))
            model = _fit(belief)
            x_pending = _tensor(pending) if len(pending) else None
            acquisition = self.acquisition(model, float(np.max(belief["y"])), x_pending, count)
            if free is not None:
                return self._search_pool(space, acquisition, x_pending, free, count)
            bounds = torch.stack([torch.zeros(space.frame_dim), torch.ones(space.frame_dim)])
            candidates, _ = optimize_acqf(
                acquisition,
                bounds=bounds.to(DTYPE),
                q=count,
                num_restarts=RESTARTS,
                raw_samples=RAW_SAMPLES,
            )
        return Proposal(space.project(candidates.detach().numpy()))

    def _in_pool(self, space: DesignSpace, points: np.ndarray, free: np.ndarray) -> Proposal:
        """Nearest free pool members to ``points``, each used once."""
        free, indices = free.copy(), []
        for point in points:
            distance = np.where(free, np.sum((space.pool - point) ** 2, axis=1), np.inf)
            indices.append(int(np.argmin(distance)))
            free[indices[-1]] = False
        return Proposal(space.pool[indices], np.array(indices))

    def _search_pool(
        self,
        space: DesignSpace,
        acquisition: AcquisitionFunction,
        x_pending: torch.Tensor | None,
        free: np.ndarray,
        count: int,
    ) -> Proposal:
        """Sequential greedy over the free members, earlier picks treated as pending."""
        free, indices = free.copy(), []
        choices = _tensor(space.pool)[:, None, :]
        for slot in range(count):
            if slot > 0:  # count > 1 means a q-acquisition, which takes pending points
                picked = _tensor(space.pool[indices])
                acquisition.set_X_pending(
                    picked if x_pending is None else torch.cat([x_pending, picked])
                )
            with torch.no_grad():
                values = acquisition(choices).numpy()
            indices.append(int(np.argmax(np.where(free, values, -np.inf))))
            free[indices[-1]] = False
        return Proposal(space.pool[indices], np.array(indices))

    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        """Predictive mean and std at ``query``, entropy of the joint predictive there;
        consecutive KL and OOD score are not computed (0) for these benchmark-only agents."""
        query = np.asarray(query, float).reshape(-1, space.frame_dim)
        n = len(belief["y"])
        if n == 0 or len(query) == 0:
            return BeliefSummary(n, 0.0, 0.0, 0.0, np.zeros(len(query)), np.ones(len(query)))
        with torch.no_grad():
            posterior = _fit(belief).posterior(_tensor(query))
            mean = posterior.mean.squeeze(-1).numpy()
            std = posterior.variance.clamp_min(0).sqrt().squeeze(-1).numpy()
            entropy = float(posterior.distribution.entropy())
        return BeliefSummary(n, entropy, 0.0, 0.0, mean, std)


class BoTorchLogEI(BoTorchAgent):
    id = "botorch-logei"
    description = "BoTorch SingleTaskGP + qLogExpectedImprovement (benchmark reference)"

    def acquisition(self, model, best, pending, count):
        return qLogExpectedImprovement(model, best_f=best, X_pending=pending)


class BoTorchUCB(BoTorchAgent):
    id = "botorch-ucb"
    description = "BoTorch SingleTaskGP + UpperConfidenceBound(beta=2) (benchmark reference)"

    def acquisition(self, model, best, pending, count):
        if pending is None and count == 1:
            return UpperConfidenceBound(model, beta=UCB_BETA)
        return qUpperConfidenceBound(model, beta=UCB_BETA, X_pending=pending)


AGENTS: dict[str, Callable[[], Agent]] = {
    BoTorchLogEI.id: BoTorchLogEI,
    BoTorchUCB.id: BoTorchUCB,
}
