"""GP Bayesian optimisation agents: ``gp-ei`` (log-EI), ``gp-ucb``, ``gp-thompson``.

Every ``update`` refits the MAP hyperparameters (``gp_model.fit``) on the standardised
observations, warm-started from the previous fit, with a PRNG key derived from the campaign
seed and the number of observations; the belief carries the fitted ``GPParams``. A proposal
conditions the GP on the observations with those hyperparameters, fantasises the pending
experiments with the Kriging believer (posterior mean as the outcome, hyperparameters kept),
then fills the batch greedily, fantasising each pick before the next. The first
``initial_design`` experiments of a campaign come from one scrambled Sobol sequence seeded
by the campaign seed (in pools: the nearest free members).

Where the next point comes from:
- finite pool: enumeration of the free members (excluded ones and earlier picks skipped);
- box, integer, categorical: multi-start gradient ascent on the relaxed frame
  (``acquisition.maximize``), then ``space.project`` rounds integers and snaps one-hot
  blocks, and the projected end points are re-scored to pick the best one;
- ``gp-thompson``: arg-max of one joint posterior sample over a candidate set of 384
  projected uniform points plus 128 Gaussian perturbations (scale 0.05) of the 4 best
  observations; in pools, over the whole pool (a random 512 free members in larger pools).

The belief is ``{"x": [n, d], "y": [n], "seed": [], "log_lengthscale": [H, d],
"log_noise": [H]}``: row ``k`` of the hyperparameters is the fit on the
first ``n - k`` observations (``default_params`` where that is none), ``H = OOD_WINDOW + 1``
rows so that the OOD score needs no fit of its own. Every fit is a deterministic function
of the observations and the seed, so replaying the observation log rebuilds the same belief.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import qmc

from agents.base import (
    Agent,
    Belief,
    BeliefSummary,
    PlanningBudget,
    Proposal,
    ProposalRequest,
    free_candidates,
    padded_to_power_of_two,
)
from agents.baselines import acquisition, gp_model
from agents.baselines.gp_model import GPData, GPParams, GPPosterior
from agents.space import DesignSpace

THOMPSON_UNIFORM, THOMPSON_LOCAL, THOMPSON_ELITES, MAX_SAMPLE_SET = 384, 128, 4, 512
REFERENCE_POINTS, OOD_WINDOW = 64, 3
FIT_HISTORY = OOD_WINDOW + 1  # fits the belief keeps: on all n observations, n - 1, ...


class Standardiser:
    """Outcome standardisation fixed by the real observations of one request."""

    def __init__(self, y: np.ndarray):
        self.mean = float(np.mean(y)) if len(y) else 0.0
        spread = float(np.std(y)) if len(y) > 1 else 0.0
        self.scale = spread if spread > 1e-12 else 1.0

    def __call__(self, y: np.ndarray) -> np.ndarray:
        return (y - self.mean) / self.scale


def _rng(key: jax.Array) -> np.random.Generator:
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())


def _sobol(space: DesignSpace, seed: int, start: int, count: int) -> np.ndarray:
    """Points ``start .. start + count`` of the campaign's scrambled Sobol sequence."""
    total = start + count
    sampler = qmc.Sobol(space.frame_dim, scramble=True, seed=seed)
    points = sampler.random_base2(max(int(np.ceil(np.log2(max(total, 2)))), 1))
    return space.project(points[start:total])


def _reference_set(space: DesignSpace) -> np.ndarray:
    """Fixed points at which entropy and KL are measured: the pool (first members) or Sobol."""
    if space.is_pool:
        return space.pool[:REFERENCE_POINTS]
    return _sobol(space, 0, 0, REFERENCE_POINTS)


def _same_point(a: np.ndarray, chosen: list[np.ndarray]) -> bool:
    return any(np.allclose(a, c, atol=1e-6) for c in chosen)


def _noisy_gaussian(post: GPPosterior, ref: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean and covariance of fresh noisy outcomes at ``ref``."""
    mean, _ = gp_model.predict(post, ref)
    cov = gp_model.covariance(post, ref) + jnp.exp(post.params.log_noise) * jnp.eye(len(ref))
    return mean, cov


def _posterior_of_first(params: GPParams, data: GPData, m: jax.Array) -> GPPosterior:
    """Posterior given the first ``m`` rows of the buffer only."""
    index = jnp.arange(data.mask.shape[0])
    return gp_model.condition(params, data._replace(mask=(index < m).astype(jnp.float32)))


def _stored(history: GPParams) -> Belief:
    """Stacked hyperparameters [FIT_HISTORY, ...] as belief entries (numpy, serialisable)."""
    return {name: np.asarray(leaf) for name, leaf in history._asdict().items()}


def _history(belief: Belief) -> GPParams:
    """The stored fits, left in numpy: jitted functions take them without eager copies."""
    return GPParams(*(np.asarray(belief[name], np.float32) for name in GPParams._fields))


def _fit_row(belief: Belief, row: int) -> GPParams:
    """The fit on the first ``n - row`` observations."""
    return jax.tree.map(lambda leaf: leaf[row], _history(belief))


@jax.jit
def _condition_on_latest(history: GPParams, data: GPData) -> GPPosterior:
    return gp_model.condition(jax.tree.map(lambda leaf: leaf[0], history), data)


@partial(jax.jit, static_argnames=("restarts", "steps"))
def _refit(data: GPData, key: jax.Array, history: GPParams, restarts: int, steps: int):
    """A new fit warm-started from the latest, pushed onto the front of the history."""
    latest = jax.tree.map(lambda leaf: leaf[0], history)
    params = gp_model.fit(data, key, latest, restarts=restarts, steps=steps)
    return jax.tree.map(lambda new, old: jnp.concatenate([new[None], old[:-1]]), params, history)


@jax.jit
def _summary(params: GPParams, data: GPData, n: jax.Array, ref: jax.Array, query: jax.Array):
    """Predictive at ``query``; entropy and KL(b_n || b_{n-1}) of noisy outcomes at ``ref``."""
    now, before = _posterior_of_first(params, data, n), _posterior_of_first(params, data, n - 1)
    q_mean, q_var = gp_model.predict(now, query)
    mean_now, cov_now = _noisy_gaussian(now, ref)
    mean_before, cov_before = _noisy_gaussian(before, ref)
    chol_now, chol_before = jnp.linalg.cholesky(cov_now), jnp.linalg.cholesky(cov_before)
    log_det_now = 2.0 * jnp.sum(jnp.log(jnp.diag(chol_now)))
    log_det_before = 2.0 * jnp.sum(jnp.log(jnp.diag(chol_before)))
    size = ref.shape[0]
    entropy = 0.5 * (log_det_now + size * (1.0 + jnp.log(2.0 * jnp.pi)))
    whitened = jax.scipy.linalg.solve_triangular(chol_before, chol_now, lower=True)
    offset = jax.scipy.linalg.solve_triangular(chol_before, mean_before - mean_now, lower=True)
    kl = 0.5 * (jnp.sum(whitened**2) + offset @ offset - size + log_det_before - log_det_now)
    return q_mean, q_var, entropy, kl


@jax.jit
def _surprise(params: GPParams, data: GPData, n: jax.Array) -> jax.Array:
    """Mean negative log predictive density of the last ``OOD_WINDOW`` of ``n`` rows, each
    under the posterior of the rows before it."""

    def one(i: jax.Array) -> jax.Array:
        mean, var = gp_model.predict(_posterior_of_first(params, data, i), data.x[i][None])
        var = var[0] + jnp.exp(params.log_noise)
        return 0.5 * ((data.y[i] - mean[0]) ** 2 / var + jnp.log(2.0 * jnp.pi * var))

    return jnp.mean(jax.vmap(one)(n - 1 - jnp.arange(OOD_WINDOW)))


class GPAgent(Agent):
    """Shared model fitting, batching and search; subclasses pick the acquisition."""

    version = "2"  # beliefs carry the fitted hyperparameters
    design_spaces = "any box, integer, categorical, pool"
    kind: ClassVar[str]

    def __init__(
        self,
        beta: float = 2.0,
        initial_design: int = 2,
        fit_restarts: int = 4,
        fit_steps: int = 100,
    ):
        self.beta = beta
        self.initial_design = initial_design
        self.fit_restarts = fit_restarts
        self.fit_steps = fit_steps

    def init_belief(self, space: DesignSpace, seed: int) -> Belief:
        default = gp_model.default_params(space.frame_dim)
        history = jax.tree.map(lambda leaf: jnp.stack([leaf] * FIT_HISTORY), default)
        return {
            "x": np.zeros((0, space.frame_dim)),
            "y": np.zeros((0,)),
            "seed": np.array(seed),
            **_stored(history),
        }

    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        """Appends the observation and refits the hyperparameters (the costly part)."""
        grown = {
            **belief,
            "x": np.vstack([belief["x"], np.asarray(x, float)[None]]),
            "y": np.append(belief["y"], float(y)),
        }
        n = len(grown["y"])
        key = jax.random.fold_in(jax.random.key(int(belief["seed"])), n)
        history = _refit(
            self._padded(grown, 0), key, _history(belief), self.fit_restarts, self.fit_steps
        )
        return {**grown, **_stored(history)}

    def _posterior(self, belief: Belief, extra: int) -> GPPosterior:
        """Posterior on the standardised observations under the stored fit, with room for
        ``extra`` fantasies."""
        return _condition_on_latest(_history(belief), self._padded(belief, extra))

    @staticmethod
    def _padded(belief: Belief, extra: int) -> GPData:
        x, y = belief["x"], belief["y"]
        return gp_model.pad(x, Standardiser(y)(y), gp_model.capacity(len(y) + extra))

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
        request = ProposalRequest(space, belief, pending, count, budget, key, excluded)
        return self.propose_many([request])[0]

    def propose_many(self, requests: list[ProposalRequest]) -> list[Proposal]:
        """Box requests whose data buffers have the same shape get their first batch item
        from one compiled call (``_first_ascents``); it changes no number, so each
        proposal equals the one a lone ``propose`` returns."""
        plans = [self._plan(request) for request in requests]
        searches = [p for p in plans if isinstance(p, _Plan)]
        if self.kind != "thompson":
            box = [p for p in searches if not p.request.space.is_pool]
            for group in _groups(box, lambda p: p.post.data.x.shape):
                relaxed = _first_ascents(
                    padded_to_power_of_two([p.post for p in group]),
                    padded_to_power_of_two([_incumbent(p.request.belief) for p in group]),
                    padded_to_power_of_two([p.request.key for p in group]),
                    self.kind,
                    self.beta,
                )
                for i, p in enumerate(group):
                    p.first_relaxed = np.asarray(relaxed[i], float)
        return [p.finish(self) if isinstance(p, _Plan) else p for p in plans]

    def _plan(self, request: ProposalRequest) -> Proposal | _Plan:
        """The initial design straight away, or what the model-based search needs."""
        space, belief, pending, count, _, _, excluded = request
        pending = np.asarray(pending, float).reshape(-1, space.frame_dim)
        free = free_candidates(space, count, excluded) if space.is_pool else None
        n = len(belief["y"])
        if n < self.initial_design:
            points = _sobol(space, int(belief["seed"]), n + len(pending), count)
            if free is None:
                return Proposal(points)
            return self._nearest_free(space, points, free)
        post = self._posterior(belief, len(pending) + count)
        for x in pending:
            post = gp_model.believe(post, jnp.asarray(x, jnp.float32))
        return _Plan(request, free, post)

    def _search(self, plan: _Plan) -> Proposal:
        """Greedy batch: each pick is fantasised before the next."""
        space, belief, _, count, *_ = plan.request
        post, free = plan.post, plan.free
        chosen: list[np.ndarray] = []
        indices: list[int] = []
        for slot in range(count):
            slot_key = jax.random.fold_in(plan.request.key, slot)
            if free is None:
                relaxed = plan.first_relaxed if slot == 0 else None
                x = self._search_box(space, post, belief, chosen, slot_key, relaxed)
            else:
                index = self._search_pool(space, post, free, slot_key)
                free[index] = False
                indices.append(index)
                x = space.pool[index]
            chosen.append(x)
            if slot + 1 < count:
                post = gp_model.believe(post, jnp.asarray(x, jnp.float32))
        return Proposal(np.stack(chosen), np.array(indices) if free is not None else None)

    def _nearest_free(self, space: DesignSpace, points: np.ndarray, free: np.ndarray) -> Proposal:
        indices = []
        for point in points:
            distance = np.where(free, np.sum((space.pool - point) ** 2, axis=1), np.inf)
            index = int(np.argmin(distance))
            free[index] = False
            indices.append(index)
        return Proposal(space.pool[indices], np.array(indices))

    def _search_pool(
        self, space: DesignSpace, post: GPPosterior, free: np.ndarray, key: jax.Array
    ) -> int:
        """Scores a fixed-shape set (the whole pool, or 512 free members for Thompson in
        larger pools, padded by repetition) so one compiled function serves every pick."""
        candidates = np.arange(len(space.pool))
        if self.kind == "thompson":
            subset_key, sample_key = jax.random.split(key)
            if len(candidates) > MAX_SAMPLE_SET:
                order = _rng(subset_key).permutation(np.flatnonzero(free))
                candidates = np.resize(order, MAX_SAMPLE_SET)
            points = jnp.asarray(space.pool[candidates], jnp.float32)
            values = np.asarray(_joint_sample(post, points, sample_key))
        else:
            points = jnp.asarray(space.pool[candidates], jnp.float32)
            values = np.asarray(acquisition.evaluate(post, points, self.kind, self.beta))
        values = np.where(free[candidates], values, -np.inf)
        return int(candidates[int(np.argmax(values))])

    def _search_box(
        self,
        space: DesignSpace,
        post: GPPosterior,
        belief: Belief,
        chosen: list[np.ndarray],
        key: jax.Array,
        relaxed: np.ndarray | None = None,
    ) -> np.ndarray:
        """Best projected point not already in the batch (a random valid one if all are);
        ``key``: the batch item's; ``relaxed``: the ascent's end points when a merged call
        has already run it."""
        if self.kind == "thompson":
            candidate_key, sample_key = jax.random.split(key)
            candidates = self._thompson_candidates(space, belief, candidate_key)
            values = _joint_sample(post, candidates.astype(np.float32), sample_key)
        else:
            if relaxed is None:
                relaxed, _ = acquisition.maximize(
                    post, _incumbent(belief), key, self.kind, self.beta
                )
            candidates = space.project(np.asarray(relaxed, float))
            values = acquisition.evaluate(post, candidates.astype(np.float32), self.kind, self.beta)
        for index in np.argsort(-np.asarray(values)):
            if not _same_point(candidates[index], chosen):
                return candidates[index]
        rng = _rng(jax.random.fold_in(key, 1))
        fallback = space.project(rng.uniform(size=(64, space.frame_dim)))
        fresh = [p for p in fallback if not _same_point(p, chosen)]
        return fresh[0] if fresh else fallback[0]

    def _thompson_candidates(
        self, space: DesignSpace, belief: Belief, key: jax.Array
    ) -> np.ndarray:
        rng = _rng(key)
        elites = belief["x"][np.argsort(-belief["y"])[:THOMPSON_ELITES]]
        local = elites[rng.integers(len(elites), size=THOMPSON_LOCAL)]
        local = local + 0.05 * rng.standard_normal(local.shape)
        uniform = rng.uniform(size=(THOMPSON_UNIFORM, space.frame_dim))
        return space.project(np.concatenate([uniform, local]))

    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        """Mean and latent std at ``query`` in frame outcome units. Entropy: differential
        entropy of fresh noisy outcomes at a fixed reference set (the first 64 pool members,
        or 64 Sobol points). Consecutive KL: KL(b_n || b_{n-1}) of that same Gaussian, both
        posteriors with the current hyperparameters and standardisation (0 before the first
        observation). OOD: mean negative log predictive density of the last 3 observations,
        each predicted from the ones before it by the GP fitted (hyperparameters and
        standardisation) on the observations before all three; 0 until that fit has 2."""
        n = len(belief["y"])
        post = self._posterior(belief, 0)
        standardiser = Standardiser(belief["y"])
        ref = jnp.asarray(_reference_set(space), jnp.float32)
        query = jnp.asarray(np.asarray(query, float).reshape(-1, space.frame_dim), jnp.float32)
        mean, var, entropy, kl = _summary(post.params, post.data, jnp.asarray(n), ref, query)
        return BeliefSummary(
            step=n,
            entropy=float(entropy) + len(ref) * np.log(standardiser.scale),
            consecutive_kl=float(kl) if n > 0 else 0.0,
            ood_score=self._ood_score(belief),
            mean=np.asarray(mean, float) * standardiser.scale + standardiser.mean,
            std=np.sqrt(np.asarray(var, float)) * standardiser.scale,
        )

    @staticmethod
    def _ood_score(belief: Belief) -> float:
        n = len(belief["y"])
        known = n - OOD_WINDOW
        if known < 2:
            return 0.0
        x, y = belief["x"], belief["y"]
        standardise = Standardiser(y[:known])
        data = gp_model.pad(x, standardise(y), gp_model.capacity(n))
        return float(_surprise(_fit_row(belief, OOD_WINDOW), data, jnp.asarray(n)))


def _incumbent(belief: Belief) -> np.ndarray:
    return belief["x"][np.argmax(belief["y"])]


@partial(jax.jit, static_argnames=("kind",))
def _first_ascents(
    posts: list[GPPosterior],
    incumbents: list[np.ndarray],
    request_keys: list[jax.Array],
    kind: acquisition.Kind,
    beta: float,
) -> jax.Array:
    """``maximize`` for the first batch item of several requests, stacked and mapped over in
    one call (``lax.map``, not ``vmap``: unbatched solves stay on LAPACK, see
    ``agents/cpu_linalg.py``; 1.1x faster here); each gets the key ``_search`` gives that
    item. End points [R, starts, d]."""
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *posts)
    keys = jnp.stack([jax.random.fold_in(key, 0) for key in request_keys])

    def search(args):
        post, incumbent, key = args
        return acquisition.maximize(post, incumbent, key, kind, beta)[0]

    return jax.lax.map(search, (stacked, jnp.stack(incumbents), keys))


def _groups(plans: list[_Plan], key: Callable[[_Plan], Hashable]) -> list[list[_Plan]]:
    grouped: dict[Hashable, list[_Plan]] = {}
    for plan in plans:
        grouped.setdefault(key(plan), []).append(plan)
    return list(grouped.values())


@dataclass
class _Plan:
    """One request between its conditioned posterior and its (possibly merged) search."""

    request: ProposalRequest
    free: np.ndarray | None  # [N] pool members still proposable
    post: GPPosterior  # with the pending experiments fantasised
    first_relaxed: np.ndarray | None = None  # merged ascent end points for the first item

    def finish(self, agent: GPAgent) -> Proposal:
        return agent._search(self)


@jax.jit
def _joint_sample(post: GPPosterior, candidates: jax.Array, key: jax.Array) -> jax.Array:
    return gp_model.sample_joint(post, candidates, key)


class GPExpectedImprovement(GPAgent):
    id = "gp-ei"
    description = "GP Bayesian optimisation with log expected improvement"
    kind = "ei"


class GPUpperConfidenceBound(GPAgent):
    """mean + sqrt(beta) * std with beta = 2 by default (BoTorch's UCB convention)."""

    id = "gp-ucb"
    description = "GP Bayesian optimisation with the upper confidence bound"
    kind = "ucb"


class GPThompson(GPAgent):
    id = "gp-thompson"
    description = "GP Bayesian optimisation with Thompson sampling"
    kind = "thompson"
