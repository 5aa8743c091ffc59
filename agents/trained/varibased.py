"""Hosted VariBAsED agents: a shipped checkpoint, its belief model and the belief-SMC planner.

- ``varibased``: continuous/integer campaigns of 1..D_max parameters (D_max = 4), boxes or
  finite pools. One padded model serves every D: frame points are padded with zeros to D_max
  and a mask in the state tells the network which coordinates exist.
- ``varibased-bandit``: one categorical parameter with 2..k_max (5) arms, binary outcomes.

The belief is the sequence-model carry and everything the planner's state needs, as numpy
arrays. Outcomes enter the network standardised on the campaign's own data
(``agents.outcome_scale``), so a campaign may report in any units: ``update`` appends the
observation to the belief's history and replays it in one compiled, parallel sequence-model
pass (``BeliefPlanning.absorb_history``). A card without an ``outcome_reference`` (the
bandit's binary outcomes) takes outcomes in its prior's units instead, and ``update`` is
one compiled sequence-model step. ``propose`` fantasises pending
experiments and earlier batch items with outcomes sampled from the agent's own predictive,
then plans with belief-SMC; the root estimate's most probable atom is proposed in a box
(after a short ascent of the reward mode's acquisition: the expected improvement in
best_found mode, an upper confidence bound in cumulative mode), its arm with the most mass
among arms. Over a pool the atoms are unused candidates drawn by
the policy density (repeats within one imagined path are allowed). ``varibased`` draws a
tenth of its prior atoms uniformly from the design space instead (``uniform_share``).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from agents import outcome_scale
from agents.base import (
    Agent,
    Belief,
    BeliefSummary,
    PlanningBudget,
    Proposal,
    ProposalRequest,
    greedy_pool_proposal,
    padded_actions,
    padded_to_power_of_two,
    requested_reward_mode,
)
from agents.belief import ood
from agents.networks.heads import Gaussian, box_log_prob, gaussian_entropy, gaussian_kl
from agents.networks.model import BeliefAgentNet, initial_carry, params_from_bytes
from agents.planning.batch import absorb_live, padded_rows
from agents.planning.model import Model
from agents.planning.smc import SMCConfig, run_smc
from agents.space import DesignSpace
from agents.training.belief_model import BeliefPlanning, HyperState, categorical_mixture
from agents.training.tasks import (
    BELIEF_FEATURES,
    Group,
    family_from_json,
    feature_arrays,
    features_of,
)

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
# Frame units per step (the frame is the unit cube). Decaying it to zero over the ascent (a
# cosine schedule) tied in best_found mode (seeds 4242 and 1000003, 128 tasks per cell): the
# median simple regret at T = 10 moved both ways within the noise (fourier D=1 8.4e-5 to
# 1.0e-4, gp D=2 0.28 to 0.23), so the picks are not limited by the ascent's last steps.
REWARD_ASCENT_LEARNING_RATE = 0.01
# Uniform points scored for the ascent's extra starts, by the campaign's number of
# parameters D: 32 per orthant of the cube, at least 128. Against 128 at D = 4 (seeds 4242
# and 1000003, 128 tasks per cell, paired 99% BCa intervals), 512 lowered the mean
# cumulative regret in all eight cells of both modes (cumulative mode: fourier 11.25 to
# 10.76 and 11.19 to 10.98, gp 42.98 to 41.68 and 41.10 to 40.52; best_found mode: gp 52.44
# to 50.19, significant) and the median simple regret at T = 10 of best_found mode in three
# of four (fourier 0.397 to 0.380 and 0.399 to 0.389, gp 1.64 to 1.61, 1.79 tied); 1024
# moved them both ways (cumulative mode: gp 42.98 to 41.21 and 41.10 to 41.52). At D = 2,
# 512 raised the cumulative regret of fourier campaigns (7.75 to 8.26, significant; 8.62 to
# 8.66) and tied in gp (16.51 to 16.47). D = 3 (256) sits between, unvalidated.
REWARD_ASCENT_RAW_SAMPLES = {1: 128, 2: 128, 3: 256, 4: 512}


def checkpoint_paths(name: str, directory: Path = CHECKPOINTS) -> tuple[Path, Path]:
    return directory / f"{name}.msgpack", directory / f"{name}.json"


def available(name: str, directory: Path = CHECKPOINTS) -> bool:
    return all(p.exists() for p in checkpoint_paths(name, directory))


@dataclass
class _Plan:
    """One proposal request between the merged first search and the rest of its batch."""

    request: ProposalRequest
    config: SMCConfig
    best_found: bool  # the campaign's reward mode, which picks the search
    hyper: HyperState
    plan_key: jax.Array
    choose_keys: jax.Array  # [count] one per batch item: its search
    fantasy_keys: jax.Array  # [count] and its fantasised outcome
    first_choose_key: jax.Array  # choose_keys[0]
    raw_samples: int  # REWARD_ASCENT_RAW_SAMPLES of the campaign's dimension
    opening: np.ndarray  # [k, frame_dim] the batch's first k points, from ``opening_pair``
    first_action: np.ndarray | None = None


def opening_pair(space: DesignSpace, earlier: np.ndarray, count: int, key: jax.Array):
    """The opening pair's points among the next ``count`` of a box campaign that has run or
    holds pending the frame points ``earlier`` [n, frame_dim]: a uniform point (drawn with
    ``key``), then its antipode in the unit cube (every coordinate moved by a half, modulo
    1); none once the campaign has two points. [k, frame_dim], k = min(count, 2 - n).

    Why: the network sees the first outcome in a frame that outcome itself fixes, so without
    an opening every campaign's first two experiments were the same two points, both at the
    edge of the cube (x = 0.03 and then 1.0 in one dimension: one point twice over for the
    periodic ``fourier`` prior). The GP agents open with two scrambled Sobol points, which
    are such a pair."""
    first = earlier[0] if len(earlier) else np.asarray(jax.random.uniform(key, (space.frame_dim,)))
    pair = space.project(np.stack([first, (first + 0.5) % 1.0]))
    return pair[len(earlier) : len(earlier) + count]


@functools.partial(jax.jit, static_argnums=1)
def _request_keys(key: jax.Array, count: int):
    """A request's keys in one compiled call (the eager splits it replaces were a tenth of
    the planner thread's time under load): pending fantasies, pool search, and per batch
    item the search and the fantasy."""
    fantasy_key, plan_key = jax.random.split(key)
    slots = jax.vmap(jax.random.split)(jax.random.split(plan_key, count))
    return fantasy_key, plan_key, slots[:, 0], slots[:, 1], slots[0, 0]


def smc_config(budget: PlanningBudget, default: PlanningBudget) -> SMCConfig:
    """The request's budget where it sets one, else the agent's default (its model card's)."""
    return SMCConfig(
        num_particles=budget.particles or default.particles,
        depth=budget.depth or default.depth,
        resampling_period=2,
        temperature=0.1,
        message_passing=True,
    )


def pool_model(planning: BeliefPlanning) -> Model:
    """Plan over a finite pool: ``params = (net_params, pool [N, A], free [N] bool)``,
    actions are candidate indices drawn by the policy density over the free candidates (mixed
    with a uniform draw by the planning's ``uniform_share``, as in a box)."""

    def logits(params, state):
        net_params, pool, free = params
        dist = planning.policy(net_params, state)
        scores = jax.vmap(box_log_prob, (None, 0, None))(dist, pool, state.features.mask)
        return categorical_mixture(scores, free, planning.uniform_share)

    def sample_actions(params, key, state, num):
        return jax.random.categorical(key, logits(params, state), shape=(num,))

    def log_prior(params, state, action):
        return jax.nn.log_softmax(logits(params, state))[action]

    def value(params, state):
        return planning.model.value(params[0], state)

    def step(params, key, state, action):
        return planning.model.step(params[0], key, state, params[1][action])

    return Model(sample_actions, log_prior, None, value, step)


class _Trained(Agent):
    """Shared loading, belief (de)serialisation, update, planning and summaries."""

    checkpoint: ClassVar[str]
    # What the belief keeps for the OOD score; part of the version, since a snapshot of
    # another layout must be replayed.
    ood_keys: ClassVar[tuple[str, ...]] = ("nll",)
    # The share of the planner's prior atoms drawn uniformly (``BeliefPlanning``).
    uniform_share: ClassVar[float] = 0.0
    # Adam steps of ``BeliefPlanning.ascend_reward`` after a box search in best_found mode.
    reward_ascent_steps: ClassVar[int] = 0
    # Uniform points that also start that ascent (the best of REWARD_ASCENT_RAW_SAMPLES).
    reward_ascent_starts: ClassVar[int] = 0
    # The cumulative-mode ascent's first bonus per predictive std (``_exploration``); 0: no
    # ascent in cumulative mode.
    exploration_bonus: ClassVar[float] = 0.0
    # Whether a box campaign opens with a pair of points (``opening_pair``) instead of two
    # searches. The first point is read from the campaign's history, which the agent keeps
    # where it standardises on the campaign's data (``outcome_scale``).
    opens_with_pair: ClassVar[bool] = False

    def __init__(self, directory: Path = CHECKPOINTS, prior: str | None = None):
        weights, card_path = checkpoint_paths(self.checkpoint, Path(directory))
        self.card = json.loads(card_path.read_text())
        net_config, self.params = params_from_bytes(weights.read_bytes())
        self.family = family_from_json(self.card["prior"])
        self.net = BeliefAgentNet(net_config)
        self.planning = BeliefPlanning(self.net, self.family, self.uniform_share)
        self.pool_model = pool_model(self.planning)
        self.prior = prior or self.family.groups[0].prior
        self.ood = self.card["ood_statistics"]
        self.planner_default = PlanningBudget(**self.card["planner_default"])
        self.scaling = outcome_scale.CampaignScaling(
            self.card,
            functools.partial(self._replay_fn, self.params),
            lambda space, mode: self._state(self.init_belief(space, 0, mode)),
        )
        tag = self.scaling.version_tag
        self.version = f"{self.card['date']}+{BELIEF_FEATURES}+{'-'.join(self.ood_keys)}{tag}"
        self._carry_tree = jax.tree.structure(initial_carry(net_config))
        # Parameters bound as constants (as in rl2): the checkpoint's leaves are host arrays,
        # and passing them made every call copy them to the device, half of an update's time.
        bound = functools.partial
        self._initial = jax.jit(bound(self.planning.initial, self.params), static_argnums=0)
        self._update = jax.jit(bound(self._update_fn, self.params))
        self._nll = jax.jit(bound(self._nll_fn, self.params))
        self._fantasise = jax.jit(bound(self._fantasise_fn, self.params))
        self._fantasise_all = jax.jit(bound(absorb_live, self._fantasise))
        self._moments = jax.jit(bound(self._moments_fn, self.params))

    # --- frame <-> network --------------------------------------------------------------
    def group(self, space: DesignSpace) -> Group:
        size = space.frame_dim
        for g in self.family.groups:
            if g.size == size and g.prior == self.prior:
                return g
        return next(g for g in self.family.groups if g.size == size)

    def action_vector(self, space: DesignSpace, x: np.ndarray) -> np.ndarray:
        """One frame point [D] or many [N, D] as network actions."""
        return padded_actions(x, self.family.action_dim)

    def outcome_frame(self, space: DesignSpace, belief: Belief) -> tuple[float, float]:
        """``(shift, scale)``: a raw frame outcome ``y`` is ``(y - shift) / scale`` to the
        network; from the campaign's outcomes so far where the card has a reference."""
        return self.scaling.frame(self.group(space), belief)

    # --- belief <-> hyper-state ---------------------------------------------------------
    def _belief_arrays(self, hyper: HyperState, previous: Gaussian) -> dict:
        """The belief dict of a hyper-state (traceable; ``ood_keys`` are kept outside)."""
        belief = {f"carry_{i}": c for i, c in enumerate(jax.tree.leaves(hyper.carry))}
        belief.update(
            mean=hyper.belief.mean,
            log_std=hyper.belief.log_std,
            previous_mean=previous.mean,
            previous_log_std=previous.log_std,
            **feature_arrays(hyper.features),
        )
        return belief

    def _hyper(self, belief: Belief, as_array=jnp.asarray) -> HyperState:
        """The planner's hyper-state of a belief; ``as_array=np.asarray`` keeps it on the host
        (no device transfer per leaf) for stacking many campaigns at once."""
        leaves = [as_array(belief[f"carry_{i}"]) for i in range(self._carry_tree.num_leaves)]
        features = features_of(belief, as_array)
        carry = jax.tree.unflatten(self._carry_tree, leaves)
        return HyperState(
            carry, Gaussian(as_array(belief["mean"]), as_array(belief["log_std"])), features
        )

    def init_belief(self, space: DesignSpace, seed: int, reward: str = "best_found") -> Belief:
        best_found = float(reward == "best_found" and "best_found" in self.family.reward_modes)
        hyper = self._initial(self.group(space), best_found)
        belief = jax.device_get(self._belief_arrays(hyper, hyper.belief))
        mode = "best_found" if best_found else "cumulative"
        history = self.scaling.empty_history(self.family.action_dim)
        return {**belief, **self._empty_ood_memory(), **history, "reward": np.array(mode)}

    def _synced(self, space: DesignSpace, belief: Belief) -> Belief:
        """Honour a ``reward`` key changed before the first observation (the harness and
        the service set the campaign's reward mode after ``init_belief``)."""
        mode = requested_reward_mode(belief, self.family.reward_modes)
        return belief if mode is None else self.init_belief(space, 0, mode)

    # --- update -------------------------------------------------------------------------
    def _update_fn(self, params, belief: dict, action_vec, outcome):
        hyper = self._hyper(belief)
        new = self.planning.absorb(params, hyper, action_vec, outcome)
        return self._belief_arrays(new, hyper.belief)

    def _replay_fn(self, params, start: dict, actions, outcomes, count):
        """The belief after a history, its sequence-model steps in one parallel call."""
        hyper, before = self.planning.absorb_history(
            params, self._hyper(start), actions, outcomes, count
        )
        return self._belief_arrays(hyper, before)

    def _nll_fn(self, params, belief: dict, action_vec, outcome):
        """Predictive NLL of the outcome under the belief before it (latent samples keyed by
        the step: a replay draws the same ones)."""
        hyper = self._hyper(belief)
        key = jax.random.fold_in(jax.random.key(0), hyper.features.t)
        return -self.planning.predictive_log_prob(params, key, hyper, action_vec, outcome)

    def _state(self, belief: Belief) -> dict:
        """The arrays the compiled update takes."""
        kept = ("reward", *self.ood_keys, *outcome_scale.HISTORY_KEYS)
        return {k: v for k, v in belief.items() if k not in kept}

    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        belief = self._synced(space, belief)
        state = self._state(belief)
        action = self.action_vector(space, x)
        self.check_outcome(y)
        if not self.scaling.enabled:
            shift, scale = self.outcome_frame(space, belief)
            outcome = np.float32((float(y) - shift) / scale)
            new = jax.device_get(self._update(state, action, outcome))
            memory = self._ood_memory(belief, state, action, outcome)
            return {**new, **memory, "reward": belief["reward"]}
        mode = str(belief["reward"])
        new, history = self.scaling.replayed(space, self.group(space), belief, mode, action, y)
        # The raw outcome: the GP-evidence score standardises its window itself.
        memory = self._ood_memory(belief, state, action, float(y))
        return {**new, **memory, **history, "reward": belief["reward"]}

    def _empty_ood_memory(self) -> dict[str, np.ndarray]:
        return {"nll": np.zeros((0,), np.float32)}

    def _ood_memory(self, belief: Belief, state: dict, action, outcome) -> dict[str, np.ndarray]:
        """The last ``window`` predictive NLLs, the newest appended (``state``: the belief's
        arrays before the observation)."""
        nll = jax.device_get(self._nll(state, action, outcome))
        recent = np.append(belief["nll"], np.float32(nll))[-self.ood["window"] :]
        return {"nll": recent.astype(np.float32)}

    def check_outcome(self, y: float) -> None:
        """Refuse an outcome the agent cannot take (a ValueError, before anything changes)."""

    # --- propose ------------------------------------------------------------------------
    def _fantasise_fn(self, params, hyper, action_vec, key):
        """Absorb an outcome sampled from the agent's own predictive at ``action_vec``."""
        latent_key, outcome_key = jax.random.split(key)
        latent = hyper.belief.mean + jnp.exp(hyper.belief.log_std) * jax.random.normal(
            latent_key, hyper.belief.mean.shape
        )
        dist = self.planning.outcome(params, latent, hyper, action_vec)
        outcome = self.planning.sample_outcome(outcome_key, dist)
        return self.planning.absorb(params, hyper, action_vec, outcome)

    # The searches read ``self.params`` inside the trace (``self`` is static): constants too.
    def _box_action(self, config: SMCConfig, best_found: bool, raw_samples: int, key, hyper):
        """The search of the campaign's reward mode, then an ascent of its acquisition
        (``reward_ascent_steps``) from the pick and ``reward_ascent_starts`` uniform starts
        (the best of ``raw_samples``) that may win over it. The planner imagines with the
        decoder alone; the acquisition is the expected improvement in best_found mode and in
        cumulative mode an upper confidence bound whose bonus falls to zero at the last
        experiment (``exploration_bonus``): with no bonus the ascent would climb the
        predictive mean and undo the planner's exploration.

        Imagining with the conditioned predictive (a GP fit per particle) once lowered the
        cumulative regret at D = 2 and 4 by 0.9-3.5, but with the cumulative-mode ascent
        after the search it no longer mattered (seeds 4242 and 1000003, 128 tasks per cell,
        paired 99% BCa intervals): the mean cumulative regret moved by -0.25 to +0.13 in the
        12 cells (fourier D=2 8.49 to 8.47, gp D=4 42.18 to 42.32, fourier D=1 7.20 to 7.21;
        gp D=2 16.41 to 16.17, the one change whose interval excludes zero), and the median
        proposal took 2.6-4.7 ms instead of 6.6-11.6 ms. In best_found mode it raised the
        median simple regret at T = 10 before the mixture (``residual.mixture``; gp D=2:
        0.27 to 0.40) and tied after it in the 9 cells rerun (gp D=2: 0.39 to 0.34)."""
        out = run_smc(self.params, key, hyper, model=self.planning.model, config=config)
        action = self.planning.action_vector(
            self.planning.decision(out.root_actions, out.root_probs)
        )
        if self.family.action_kind != "box" or not self.reward_ascent_steps:
            return action
        if best_found:
            exploration = 0.0
        elif self.exploration_bonus:
            exploration = self._exploration(hyper.features.t)
        else:
            return action
        return self.planning.ascend_reward(
            self.params,
            jax.random.fold_in(key, 1),  # the search keeps ``key``
            hyper,
            action,
            self.reward_ascent_steps,
            REWARD_ASCENT_LEARNING_RATE,
            self.reward_ascent_starts,
            raw_samples,
            exploration,
        )

    def _exploration(self, t: jax.Array) -> jax.Array:
        """The cumulative-mode bonus per predictive std before experiment ``t + 1``:
        ``exploration_bonus`` at the first, falling linearly to zero at the last of the
        trained horizon, where only the outcome itself is worth anything."""
        horizon = self.family.horizon
        remaining = jnp.maximum(horizon - 1 - t, 0) / (horizon - 1)
        return self.exploration_bonus * remaining

    @functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
    def _plan_box(self, config: SMCConfig, best_found: bool, raw_samples: int, key, hyper):
        return self._box_action(config, best_found, raw_samples, key, hyper)

    @functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
    def _plan_boxes(self, config: SMCConfig, best_found: bool, raw_samples: int, keys, hypers):
        """``_plan_box`` vmapped over campaigns: one compiled search for a merged batch."""
        search = functools.partial(self._box_action, config, best_found, raw_samples)
        return jax.vmap(search)(keys, hypers)

    @functools.partial(jax.jit, static_argnums=(0, 1))
    def _plan_pool(self, config: SMCConfig, pool, free, key, hyper):
        out = run_smc((self.params, pool, free), key, hyper, model=self.pool_model, config=config)
        weight = jnp.zeros(pool.shape[0]).at[out.root_actions].add(out.root_probs)
        return jnp.argmax(jnp.where(free, weight, -1.0))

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
        """The first batch item of every box campaign with the same planner budget comes from
        one vmapped search (``_plan_boxes``, padded to a power of two so merged calls compile
        for a few sizes); each campaign's keys are its own, so a merged proposal is the one
        a lone ``propose`` plans."""
        plans = [self._plan(request) for request in requests]
        box = [p for p in plans if not p.request.space.is_pool and not len(p.opening)]
        by_search: dict[tuple[SMCConfig, bool, int], list[_Plan]] = {}
        for plan in box:
            by_search.setdefault((plan.config, plan.best_found, plan.raw_samples), []).append(plan)
        for search, group in by_search.items():
            hypers = padded_to_power_of_two([p.hyper for p in group])
            actions = self._plan_boxes(
                *search,
                jnp.stack(padded_to_power_of_two([p.first_choose_key for p in group])),
                jax.tree.map(lambda *x: np.stack(x), *hypers),  # host arrays: one transfer
            )
            for plan, action in zip(group, np.asarray(actions), strict=False):
                plan.first_action = action
        return [self._finish(plan) for plan in plans]

    def _plan(self, request: ProposalRequest) -> _Plan:
        """The campaign's hyper-state with its pending experiments fantasised, and its keys."""
        space, belief, pending, count, budget, key, _ = request
        hyper = self._hyper(self._synced(space, belief), np.asarray)
        fantasy_key, plan_key, choose_keys, fantasy_keys, first = _request_keys(key, count)
        pending = np.asarray(pending, np.float32).reshape(-1, space.frame_dim)
        if len(pending):
            actions, live = padded_rows(self.action_vector(space, pending))
            hyper = self._fantasise_all(hyper, actions, live, fantasy_key)
        config = smc_config(budget, self.planner_default)
        best_found = bool(hyper.features.best_found > 0)
        box = self.family.action_kind == "box" and not space.is_pool
        raw_samples = REWARD_ASCENT_RAW_SAMPLES[space.frame_dim] if box else 0
        opening = np.zeros((0, space.frame_dim))
        if box and self.opens_with_pair and self.scaling.enabled:
            run = np.asarray(belief[outcome_scale.HISTORY_KEYS[0]])[:, : space.frame_dim]
            opening = opening_pair(space, np.concatenate([run, pending]), count, choose_keys[0])
        return _Plan(
            request, config, best_found, hyper, plan_key, choose_keys, fantasy_keys, first,
            raw_samples, opening,
        )  # fmt: skip

    def _finish(self, plan: _Plan) -> Proposal:
        """The whole batch: each item is planned after the ones before it are fantasised."""
        space, count, hyper = plan.request.space, plan.request.count, plan.hyper
        if space.is_pool:
            return self._propose_pool(
                space, hyper, count, plan.config, plan.plan_key, plan.request.excluded
            )
        points = []
        for slot in range(count):
            action = plan.first_action if slot == 0 else None
            if slot < len(plan.opening):
                action = plan.opening[slot]
            elif action is None:
                action = self._plan_box(
                    plan.config, plan.best_found, plan.raw_samples, plan.choose_keys[slot], hyper
                )
            points.append(self.frame_point(space, np.asarray(action)))
            if slot + 1 < count:  # the last item's outcome conditions nothing
                hyper = self._fantasise(
                    hyper,
                    jnp.asarray(self.action_vector(space, points[-1])),
                    plan.fantasy_keys[slot],
                )
        return Proposal(np.stack(points))

    def frame_point(self, space: DesignSpace, action: np.ndarray) -> np.ndarray:
        return space.project(action[: space.frame_dim])

    def _propose_pool(self, space, hyper, count, config, key, excluded) -> Proposal:
        pool = self.action_vector(space, space.pool)
        return greedy_pool_proposal(
            space,
            hyper,
            count,
            key,
            excluded,
            pool,
            lambda hyper, free, key: self._plan_pool(config, pool, free, key, hyper),
            self._fantasise,
        )

    # --- summaries ----------------------------------------------------------------------
    def _moments_fn(self, params, hyper, actions):
        """The predictive the agent acts on: for real-valued outcomes the conditioned one of
        the ascent (``BeliefPlanning.corrected_outcome``), which passes through what was
        measured; for binary ones the belief mixture's probability."""
        if self.family.outcome_kind != "bernoulli":
            dist = jax.vmap(self.planning.corrected_outcome(params, hyper))(actions)
            return dist.mean, jnp.exp(dist.log_std)
        # A fixed key, made inside the trace: a summary is a function of the belief alone,
        # and an eager key cost a tenth of a millisecond per call.
        keys = jax.random.split(jax.random.key(0), actions.shape[0])
        return jax.vmap(self.planning.predictive_moments, (None, 0, None, 0))(
            params, keys, hyper, actions
        )

    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        belief = self._synced(space, belief)  # before any data: in the campaign's reward mode
        # Host arrays, one transfer with the call: ``jnp.asarray`` per leaf cost 0.7 ms.
        hyper = self._hyper(belief, np.asarray)
        query = np.asarray(query, np.float32).reshape(-1, space.frame_dim)
        mean, std = self._moments(hyper, self.action_vector(space, query))
        shift, scale = self.outcome_frame(space, belief)
        mean = np.asarray(mean, float) * scale + shift
        std = np.asarray(std, float) * scale
        current = Gaussian(belief["mean"], belief["log_std"])
        previous = Gaussian(belief["previous_mean"], belief["previous_log_std"])
        step = int(belief["t"])
        return BeliefSummary(
            step=step,
            entropy=float(gaussian_entropy(current)),
            consecutive_kl=float(gaussian_kl(current, previous)) if step else 0.0,
            ood_score=self.ood_score(belief),
            mean=mean,
            std=std,
        )

    def ood_score(self, belief: Belief) -> float:
        """Mean recent predictive NLL, standardised against in-prior campaigns at that step."""
        recent = np.asarray(belief["nll"])
        if recent.size == 0:
            return 0.0
        step = min(int(belief["t"]), len(self.ood["mean"])) - 1
        return float((recent.mean() - self.ood["mean"][step]) / self.ood["std"][step])


class VariBAsEDAgent(_Trained):
    id = "varibased"
    checkpoint = "varibased"
    description = "meta-trained belief model (S5, Gaussian belief) + belief-SMC planner"
    design_spaces = "1-4 continuous/integer parameters, or a pool of such candidates"
    ood_keys = ood.RING_KEYS  # the GP-evidence score of ``agents.belief.ood``
    # Chosen on validation tasks (seed 4242, 128 per cell, cumulative mode) among 0, 0.1,
    # 0.25 and 0.5: there 0.1 cut the mean cumulative regret of 1-D campaigns by 1.3 and tied
    # at D=2 and D=4. On a second validation seed (5151) and on the benchmark's held-out tasks
    # it ties (1-D: +0.5 and +0.4; -0.2 and -1.1). On every seed fewer 1-D campaigns settle on
    # a local optimum the policy head keeps pointing at. It is also the share of uniform
    # actions the training acted with. Rechecked at the 32 x 1 default (seeds 1000003 and
    # 4242, all 16 cells): 0 lowered the mean cumulative regret by 0.90 and 0.56 but raised
    # the final simple regret by 0.019 and 0.034, most in the 1-D cells; 0.25
    # and 0.4 raised the cumulative regret by 0.49-0.88. 0.1 stays.
    uniform_share = 0.1
    # On validation tasks (seeds 4242 and 1000003, 128 per cell, best_found mode) 30 steps
    # lowered the median simple regret at T = 10 with a 99% bootstrap interval of the change
    # below zero in gp D=1 on both seeds (0.0011 to 0.00022, 0.0016 to 0.000056), gp D=2
    # (0.50 to 0.24) and fourier D=2 (0.25 to 0.12) on one; no cell got significantly worse
    # (fourier D=1: 0.0018 to 0.0028, interval [-0.0016, 0.0052]). In cumulative mode,
    # climbing the predictive mean raised the mean cumulative regret in 5 of 6 cells of seed
    # 4242 (by 0.04-3.4), so it is off there; 100 steps or a rate of 0.03 did no better.
    # The ascent climbs the predictive conditioned on the remembered observations
    # (``agents.belief.residual``). Against the decoder's own (seeds 4242 and 1000003, 128
    # tasks per cell): median simple regret at T = 10 of 1-D campaigns 1.7-3.5x lower, at
    # D = 2 and 4 within the intervals either way (0.17 to 0.13, 0.12 to 0.15, ...); at
    # T = 20 lower in all 12 cells, the paired mean falling significantly in fourier D=1
    # and D=2 of seed 1000003 and in no cell rising significantly. Also starting from the
    # incumbent (best of two ends) raised the T = 10 median at gp D=2 to 0.53 (seed 4242).
    reward_ascent_steps = 30
    # Against two searches (seeds 4242 and 1000003, 128 tasks per cell, 256 paired per cell,
    # 99% BCa intervals), opening with the pair lowered the mean cumulative regret in all 12
    # cells. Cumulative mode: fourier D=1 6.54 to 5.18, D=2 8.18 to 7.36, D=4 10.87 to 10.03;
    # gp D=1 5.01 to 4.54, D=2 16.60 to 15.34, D=4 41.10 to 39.25 (fourier D=1 and D=4
    # significant). best_found mode: fourier 7.08 to 6.83, 11.72 to 10.33, 13.85 to 13.29;
    # gp 7.06 to 6.58, 21.18 to 20.37, 50.24 to 49.21 (fourier D=2 and gp D=1 significant).
    # Its median simple regret at T = 10 fell in 11 of the 12 seed-cells (fourier D=2 0.205
    # to 0.048 and 0.107 to 0.080, gp D=4 1.79 to 1.51) and rose in gp D=2 on seed 4242 (0.158
    # to 0.248; 0.197 to 0.126 on the other). Without it, every 1-D campaign opened at x =
    # 0.03 and 1.0, the same point of a periodic fourier task; on seed 4242 in cumulative
    # mode 35 of 128 ended over 0.05 from the optimum, and the 8 worst never measured the
    # middle of the interval.
    opens_with_pair = True
    # best_found mode's reward sums to the best value found by the horizon. Against the pick
    # alone (seeds 4242 and 1000003, 128 tasks per cell, paired 99% BCa intervals), 4 starts
    # (the best of 128 uniform points) lowered the mean final simple regret (T = 20)
    # in all 12 cells, significantly in 8: fourier D=1 (0.045 to 1.7e-5), gp D=1 (0.018 to
    # 1.6e-5) and fourier D=4 (0.34 to 0.29) on both seeds, gp D=2 (0.36 to 0.23) and gp D=4
    # (1.34 to 1.15) on one. They cost the middle of the campaign at D <= 2: the median
    # simple regret at T = 10 rose 2-6x in 1-D and at fourier D=2 from 0.14 to 0.20, and the
    # cumulative regret rose significantly in those 8 cells; at D=4 both fell in every cell
    # (gp D=4: T = 10 median 1.84 to 1.72). 8 starts of 256 tied with these on the final
    # regret in 11 cells (and were higher in gp D=2 of one seed) at 1.7x their cost: 2.4 ms
    # a proposal against 1.4 ms, and 1.0 ms without starts (a 2-D campaign).
    # Starting from the search's 8 best atoms instead lowered the final simple regret less
    # (fourier D=1: 0.0022 and 0.00015).
    reward_ascent_starts = 4
    # GP-UCB's bonus (sqrt 2, beta = 2) at the first experiment. Against no cumulative-mode
    # ascent (validated at 1.414; seeds 4242 and 1000003, 128 tasks per cell, paired 99% BCa
    # intervals) the mean cumulative regret fell at D = 4 on both seeds, significantly in
    # fourier D=4 (14.05 to 12.52, 13.81 to 11.71) and gp D=4 (49.5 to 44.8) on one, and in
    # gp D=1 within the intervals (6.00 to 5.30, 6.18 to 5.18); the other cells tied
    # (fourier D=1: 6.85 to 7.02, 6.67 to 6.71). The final simple regret fell at D = 4
    # (fourier: 0.49 to 0.29). A bonus held at sqrt 2 raised the 1-D regret (fourier: 7.90),
    # one of sqrt(2 log(T - t)) raised every cell (fourier D=1: 9.02); one falling as the
    # square root of the remaining share tied with the linear fall, and a first bonus of 1
    # or 2 did no better. Without the uniform starts (the pick's ascent alone) fourier D=4
    # fell less (12.84); 8 starts tied with 4 in the D = 2 and 4 cells of both seeds.
    # Rechecked over the mixed predictive (``residual.mixture``): a bonus held at sqrt 2 up
    # to the last experiment found the 1-D optimum more often (mean final simple regret,
    # fourier D=1 0.23 to 0.09 and 0.20 to 0.12, gp D=1 0.09 to 0.04 and 0.13 to 0.06) but
    # lowered the 1-D cumulative regret only within the intervals (fourier 7.75 to 7.30, gp
    # 6.06 to 5.68) and raised it at D = 2 and 4 (fourier D=4 11.42 to 12.73, gp D=4 42.2 to
    # 47.9, both significant). In best_found mode, adding the bonus to the expected
    # improvement or climbing the bound instead raised the median simple regret at T = 10
    # at D >= 2 (fourier D=2 0.19 to 0.25 and 0.28).
    exploration_bonus = math.sqrt(2.0)

    def unsupported_reason(self, space: DesignSpace) -> str | None:
        if any(p.type == "categorical" for p in space.parameters):
            return f"{self.id} takes continuous and integer parameters only"
        if space.frame_dim > self.family.action_dim:
            return f"{self.id} was trained for up to {self.family.action_dim} parameters"
        return None

    def _empty_ood_memory(self) -> dict[str, np.ndarray]:
        return ood.empty_ring(self.family.action_dim, self.ood["window"])

    def _ood_memory(self, belief: Belief, state: dict, action, outcome) -> dict[str, np.ndarray]:
        return ood.remember(belief, int(state["t"]), action, outcome)

    def ood_score(self, belief: Belief) -> float:
        return ood.score(self.ood, belief)


class VariBAsEDBanditAgent(_Trained):
    id = "varibased-bandit"
    checkpoint = "varibased-bandit"
    description = "meta-trained belief model + belief-SMC on Beta(1,1) Bernoulli bandits"
    design_spaces = "one categorical parameter with 2-5 choices, binary outcome"

    def unsupported_reason(self, space: DesignSpace) -> str | None:
        if len(space.parameters) != 1 or space.parameters[0].type != "categorical":
            return f"{self.id} needs exactly one categorical parameter (the arms)"
        if space.is_pool:
            return f"{self.id} pulls arms repeatedly; a candidate pool forbids re-measuring"
        arms = [g.size for g in self.family.groups]
        if space.frame_dim not in arms:
            return f"{self.id} was trained for {min(arms)}-{max(arms)} arms"
        return None

    def check_outcome(self, y: float) -> None:
        if y not in (0.0, 1.0):
            raise ValueError(f"{self.id} needs binary outcomes (0 or 1 in the frame), got {y}")

    def frame_point(self, space: DesignSpace, action: np.ndarray) -> np.ndarray:
        return np.eye(space.frame_dim)[int(np.argmax(action[: space.frame_dim]))]

    def init_belief(self, space: DesignSpace, seed: int, reward: str = "cumulative") -> Belief:
        return super().init_belief(space, seed, reward)


def calibrate(directory: Path = CHECKPOINTS, name: str = "varibased") -> dict:
    """Recompute what ``basil train`` writes into a card at the end of training from its
    checkpoint (the OOD statistics, and for real-valued outcomes the outcome reference),
    for a card written before they changed."""
    from agents.training.train import HELD_OUT_SEED, ood_statistics, outcome_reference
    from agents.training.varibased import VariBAsEDConfig

    agent = {a.checkpoint: a for a in (VariBAsEDAgent, VariBAsEDBanditAgent)}[name](directory)
    smc = VariBAsEDConfig(**agent.card["hyperparameters"]).smc()
    update = {
        "ood_statistics": ood_statistics(agent.planning, smc, agent.params, seed=HELD_OUT_SEED)
    }
    if agent.family.outcome_kind != "bernoulli":
        update["outcome_reference"] = outcome_reference(agent.planning, smc, agent.params)
    card_path = checkpoint_paths(name, Path(directory))[1]
    card_path.write_text(json.dumps(agent.card | update, indent=2) + "\n")
    return update


if __name__ == "__main__":
    print(json.dumps(calibrate(), indent=2))
