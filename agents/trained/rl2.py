"""The hosted ``rl2`` agent: a recurrent-PPO policy with a post-hoc Laplace belief.

- ``init_belief`` is the initial carry after the empty first input; ``update`` is one
  jit-compiled call with fixed shapes, from the belief's arrays to the next belief's: one
  sequence-model step (``BeliefPlanning.absorb``, the same hyper-state VariBAsED keeps), the
  predictive NLL of the outcome (for the OOD score) and one Laplace precision update
  (``agents.belief.laplace``; by default Markov "sum Sigma" with window 1: one Jacobian, of
  the newest input, in reverse mode, 32 VJPs). The network parameters are bound into the
  compiled functions at construction, so a call passes only the belief.
- ``propose`` samples the tanh-Gaussian policy, projected onto the design space. Pending
  experiments and earlier items of a batch are fantasised first with the outcome decoder's
  predictive mean (a "believer" fill). Over a finite pool, the unused candidates are drawn
  in proportion to the policy density of their pre-tanh preimage (the density of the
  squashed box itself diverges on the faces, where min-max scaled pools put candidates).
- ``summarize``: entropy and consecutive KL of the Laplace belief ``N(z_t, Lambda_t^-1)``
  over the 32-d belief features ``z_t`` the policy reads; predictive mean/std at query points
  from the outcome decoder (trained beside PPO with the VRNN ELBO, averaged over 16 latent
  samples of the VRNN belief); OOD score = the GP-evidence surprise of the recent
  observations (``agents.belief.ood``; its in-prior statistics are in the model card).

Outcomes enter the network standardised with the statistics of the group (prior, D) the
agent is told to assume (``prior``). A card with an ``outcome_reference`` standardises on the
campaign's own data instead, as ``varibased`` does (``agents.outcome_scale``: ``update``
replays the history, sequence model and Laplace precision, in one compiled scan). The
shipped card has none: on validation tasks in the prior's own units (seed 555, 64 tasks,
cumulative mode) that cost the shipped policy 1.4 to 6.2 more cumulative regret per cell,
near a random search's, while ``varibased`` lost 1 to 3.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from agents import outcome_scale
from agents.base import (
    Agent,
    Belief,
    BeliefSummary,
    PlanningBudget,
    Proposal,
    greedy_pool_proposal,
    padded_actions,
    requested_reward_mode,
)
from agents.belief import laplace, ood
from agents.networks.heads import (
    Gaussian,
    box_sample,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
)
from agents.networks.model import BeliefAgentNet, initial_carry
from agents.planning.batch import absorb_live, padded_rows
from agents.space import DesignSpace
from agents.training.belief_model import BeliefPlanning, HyperState
from agents.training.rl2 import CHECKPOINT_DIR, Campaigns, load_checkpoint, rollout
from agents.training.tasks import (
    BELIEF_FEATURES,
    Group,
    TaskFamily,
    feature_arrays,
    feature_vector,
    features_of,
)

CHECKPOINT = CHECKPOINT_DIR / "rl2.msgpack"
# b2: fixed-size NLL ring buffer; b3: the campaign's ``reward`` key; b4: a 20-slot buffer;
# b5: a ring of recent observations for the GP-evidence OOD score instead of NLLs
BELIEF_LAYOUT = "b5"
_EDGE = 1e-3  # pool candidates on the box faces are scored just inside them


class _CarryCodec:
    """The sequence-model carry <-> one real vector phi (S5 carries are complex)."""

    def __init__(self, template):
        flat, self._unravel = ravel_pytree(template)
        self._complex = jnp.iscomplexobj(flat)
        self._size = flat.shape[0]

    def to_phi(self, carry) -> jax.Array:
        flat = ravel_pytree(carry)[0]
        return jnp.concatenate([flat.real, flat.imag]) if self._complex else flat

    def from_phi(self, phi: jax.Array):
        if self._complex:
            phi = jax.lax.complex(phi[: self._size], phi[self._size :])
        return self._unravel(phi)


class RL2State(NamedTuple):
    """What a belief holds, as arrays of fixed shapes."""

    hyper: HyperState  # sequence-model carry, VRNN belief head and task features
    laplace: laplace.LaplaceState
    previous: laplace.GaussianBelief  # the Laplace belief before the latest observation


class RL2Agent(Agent):
    id = "rl2"
    description = "RL² baseline: S5 policy trained with recurrent PPO, post-hoc Laplace belief"
    design_spaces = "1-4 continuous/integer parameters, or a pool of such candidates"

    def __init__(
        self,
        checkpoint: Path = CHECKPOINT,
        prior: str | None = None,
        laplace_variant: laplace.Variant = "markov",
        laplace_window: int = 1,
        prior_precision: float = 1.0,
    ):
        loaded = load_checkpoint(Path(checkpoint))
        self.card = json.loads(Path(checkpoint).with_suffix(".json").read_text())
        self.config, self.family, self.params = loaded
        self.net = BeliefAgentNet(loaded.config.network(self.family))
        self.planning = BeliefPlanning(self.net, self.family)
        self.prior = prior or self.family.groups[0].prior
        self.ood = self.card.get("ood_statistics")  # None until ``calibrate`` has run
        if self.ood is not None and self.ood.get("score") != "gp-evidence":
            self.ood = None  # statistics of an older score would misread this one
        self.scaling = outcome_scale.CampaignScaling(
            self.card,
            outcome_scale.stepwise(partial(self._update_belief_fn, self.params)),
            lambda space, mode: self._arrays(space, self.init_belief(space, 0, mode)),
        )
        # The belief layout is part of the version: a snapshot of another layout is replayed.
        tag = self.scaling.version_tag
        self.version = f"{self.card['date']}+{BELIEF_LAYOUT}+{BELIEF_FEATURES}{tag}"
        self.variant, self.window, self.prior_precision = (
            laplace_variant,
            laplace_window,
            prior_precision,
        )
        self.ood_window = self.ood["window"] if self.ood else ood.WINDOW
        template = initial_carry(self.net.config)
        self._codec = _CarryCodec(template)
        self._carry_structure = jax.tree.structure(template)
        self._input_dim = self.family.action_dim + 1 + self.family.state_dim
        # Parameters bound as constants: passing their 164 leaves costs about 0.1 ms a call,
        # a tenth of the update's budget.
        self._initial = jax.jit(partial(self._initial_fn, self.params), static_argnums=0)
        self._update = jax.jit(partial(self._update_belief_fn, self.params))
        self._hyper_of = jax.jit(lambda belief: self._unpack(belief).hyper)
        self._act = jax.jit(partial(self._act_fn, self.params))
        self._fantasise = jax.jit(partial(self._fantasise_fn, self.params))
        self._fantasise_all = jax.jit(partial(absorb_live, self._fantasise))
        self._pool_scores = jax.jit(partial(self._pool_scores_fn, self.params))
        self._summary = jax.jit(partial(self._summary_fn, self.params))

    def unsupported_reason(self, space: DesignSpace) -> str | None:
        if any(p.type == "categorical" for p in space.parameters):
            return f"{self.id} takes continuous and integer parameters only"
        if space.frame_dim > self.family.action_dim:
            return f"{self.id} was trained for up to {self.family.action_dim} parameters"
        return None

    # --- frame <-> network --------------------------------------------------------------
    def group(self, space: DesignSpace) -> Group:
        size = space.frame_dim
        matching = [g for g in self.family.groups if g.size == size]
        return next((g for g in matching if g.prior == self.prior), matching[0])

    def action_vector(self, space: DesignSpace, x: np.ndarray) -> np.ndarray:
        return padded_actions(x, self.family.action_dim)

    # --- the Laplace readout z = f(x; phi) ---------------------------------------------
    def _readout(self, params):
        a_dim = self.family.action_dim

        def readout(phi, u):
            action, outcome, state = u[:a_dim], u[a_dim], u[a_dim + 1 :]
            _, belief = self.net.apply(
                params, self._codec.from_phi(phi), action, outcome, state, False,
                method="encode_step",
            )  # fmt: skip
            return belief.mean

        return readout

    # --- belief <-> arrays (pure: used inside the compiled functions) -------------------
    @staticmethod
    def _pack(state: RL2State) -> dict[str, jax.Array]:
        hyper, lap = state.hyper, state.laplace
        belief = {f"carry_{i}": c for i, c in enumerate(jax.tree.leaves(hyper.carry))}
        return belief | {
            "mean": hyper.belief.mean,
            "log_std": hyper.belief.log_std,
            **feature_arrays(hyper.features),
            "laplace_inputs": lap.inputs,
            "laplace_count": lap.count,
            "precision": lap.precision,
            "previous_mean": state.previous.mean,
            "previous_precision": state.previous.precision,
        }

    def _unpack(self, belief: Belief) -> RL2State:
        structure = self._carry_structure
        leaves = [jnp.asarray(belief[f"carry_{i}"]) for i in range(structure.num_leaves)]
        features = features_of(belief)
        gaussian = Gaussian(jnp.asarray(belief["mean"]), jnp.asarray(belief["log_std"]))
        hyper = HyperState(jax.tree.unflatten(structure, leaves), gaussian, features)
        lap = laplace.LaplaceState(
            jnp.asarray(belief["laplace_inputs"]),
            jnp.asarray(belief["laplace_count"], jnp.int32),
            jnp.asarray(belief["precision"]),
        )
        previous = laplace.GaussianBelief(
            jnp.asarray(belief["previous_mean"]), jnp.asarray(belief["previous_precision"])
        )
        return RL2State(hyper, lap, previous)

    def _initial_fn(self, params, group: Group, best_found) -> dict[str, jax.Array]:
        hyper = self.planning.initial(params, group, best_found)
        lap = laplace.init(
            self.window, self._input_dim, self.net.config.latent_dim, self.prior_precision
        )
        previous = laplace.GaussianBelief(hyper.belief.mean, lap.precision)
        return self._pack(RL2State(hyper, lap, previous))

    def init_belief(
        self,
        space: DesignSpace,
        seed: int,
        reward: Literal["best_found", "cumulative"] = "best_found",
    ) -> Belief:
        best_found = float(reward == "best_found" and "best_found" in self.family.reward_modes)
        belief = jax.device_get(self._initial(self.group(space), jnp.float32(best_found)))
        ring = ood.empty_ring(self.family.action_dim, self.ood_window)
        history = self.scaling.empty_history(self.family.action_dim)
        mode = np.array("best_found" if best_found else "cumulative")
        return {**belief, **ring, **history, "reward": mode}

    def hyper_state(self, space: DesignSpace, belief: Belief) -> HyperState:
        """The planner's hyper-state of a campaign belief."""
        return self._hyper_of(self._arrays(space, belief))

    def _arrays(self, space: DesignSpace, belief: Belief) -> Belief:
        """The numeric belief the compiled functions take, in the campaign's reward mode (a
        ``reward`` key set after ``init_belief`` re-initialises a belief with no data)."""
        mode = requested_reward_mode(belief, self.family.reward_modes)
        if mode is not None:
            belief = self.init_belief(space, 0, mode)
        kept = ("reward", *ood.RING_KEYS, *outcome_scale.HISTORY_KEYS)
        return {k: v for k, v in belief.items() if k not in kept}

    def outcome_frame(self, space: DesignSpace, belief: Belief) -> tuple[float, float]:
        """``(shift, scale)``: a raw frame outcome ``y`` is ``(y - shift) / scale`` to the
        network (``agents.outcome_scale``)."""
        return self.scaling.frame(self.group(space), belief)

    # --- update -------------------------------------------------------------------------
    def _absorb_fn(self, params, hyper: HyperState, lap, action_vec, outcome):
        """One observation: (next hyper-state, next Laplace state)."""
        new = self.planning.absorb(params, hyper, action_vec, outcome)
        state = feature_vector(new.features, self.family)
        u = jnp.concatenate([action_vec, outcome[None], state])
        phi = self._codec.to_phi(new.carry)
        return new, laplace.update(self._readout(params), lap, phi, u, self.variant)

    def _update_belief_fn(self, params, belief: Belief, action_vec, outcome):
        state = self._unpack(belief)
        hyper, lap = self._absorb_fn(params, state.hyper, state.laplace, action_vec, outcome)
        previous = laplace.GaussianBelief(state.hyper.belief.mean, state.laplace.precision)
        return self._pack(RL2State(hyper, lap, previous))

    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        arrays = self._arrays(space, belief)
        action = self.action_vector(space, x)
        mode = "best_found" if arrays["best_found"] else "cumulative"
        if self.scaling.enabled:
            new, history = self.scaling.replayed(space, self.group(space), belief, mode, action, y)
            # The raw outcome: the GP-evidence score standardises its window itself.
            ring = ood.remember(belief, int(arrays["t"]), action, float(y))
            return {**new, **ring, **history, "reward": np.array(mode)}
        shift, scale = self.outcome_frame(space, belief)
        outcome = np.float32((float(y) - shift) / scale)
        new = jax.device_get(self._update(arrays, action, outcome))
        ring = ood.remember(belief, int(arrays["t"]), action, outcome)
        return {**new, **ring, "reward": np.array(mode)}

    # --- propose ------------------------------------------------------------------------
    def _act_fn(self, params, hyper: HyperState, key):
        return box_sample(key, self.planning.policy(params, hyper)) * hyper.features.mask

    def _fantasise_fn(self, params, hyper: HyperState, action_vec, key):
        """Absorb the predictive mean outcome at ``action_vec`` (a believer fill)."""
        mean, _ = self.planning.predictive_moments(params, key, hyper, action_vec)
        return self.planning.absorb(params, hyper, action_vec, mean)

    def _pool_scores_fn(self, params, hyper: HyperState, pool, free, key):
        """Gumbel-perturbed policy log-densities of the pool's pre-tanh preimages."""
        dist = self.planning.policy(params, hyper)
        pre_tanh = jnp.arctanh(jnp.clip(2.0 * pool - 1.0, -1.0 + _EDGE, 1.0 - _EDGE))
        log_density = jnp.sum(gaussian_log_prob(dist, pre_tanh) * hyper.features.mask, axis=-1)
        gumbel = jax.random.gumbel(key, log_density.shape)
        return jnp.where(free, log_density + gumbel, -jnp.inf)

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
        hyper = self.hyper_state(space, belief)
        fantasy_key, act_key = jax.random.split(key)
        pending = self.action_vector(space, np.asarray(pending).reshape(-1, space.frame_dim))
        if len(pending):
            hyper = self._fantasise_all(hyper, *padded_rows(pending), fantasy_key)
        if space.is_pool:
            return self._propose_pool(space, hyper, count, act_key, excluded)
        points = []
        for k in jax.random.split(act_key, count):
            choose_key, fantasy = jax.random.split(k)
            action = np.asarray(self._act(hyper, choose_key))
            points.append(space.project(action[: space.frame_dim]))
            chosen = jnp.asarray(self.action_vector(space, points[-1]))
            hyper = self._fantasise(hyper, chosen, fantasy)
        return Proposal(np.stack(points))

    def _propose_pool(self, space, hyper, count, key, excluded) -> Proposal:
        pool = self.action_vector(space, space.pool)
        return greedy_pool_proposal(
            space,
            hyper,
            count,
            key,
            excluded,
            pool,
            lambda hyper, free, key: np.argmax(self._pool_scores(hyper, pool, free, key)),
            self._fantasise,
        )

    # --- summaries ----------------------------------------------------------------------
    def _summary_fn(self, params, belief: Belief, actions):
        """Predictive moments at ``actions`` [Q, action_dim], Laplace entropy and KL (latent
        samples from a fixed key made inside the trace: a summary depends on the belief
        alone)."""
        state = self._unpack(belief)
        keys = jax.random.split(jax.random.key(0), actions.shape[0])
        moments = jax.vmap(self.planning.predictive_moments, (None, 0, None, 0))
        mean, std = moments(params, keys, state.hyper, actions)
        current = laplace.GaussianBelief(state.hyper.belief.mean, state.laplace.precision)
        return mean, std, laplace.entropy(current), laplace.kl_divergence(current, state.previous)

    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        query = np.asarray(query, np.float32).reshape(-1, space.frame_dim)
        mean, std, entropy, kl = jax.device_get(
            self._summary(self._arrays(space, belief), self.action_vector(space, query))
        )
        shift, scale = self.outcome_frame(space, belief)
        step = int(belief["t"])
        return BeliefSummary(
            step=step,
            entropy=float(entropy),
            consecutive_kl=float(kl) if step else 0.0,
            ood_score=self.ood_score(belief),
            mean=np.asarray(mean, float) * scale + shift,
            std=np.asarray(std, float) * scale,
        )

    def ood_score(self, belief: Belief) -> float:
        return 0.0 if self.ood is None else ood.score(self.ood, belief)


# --- campaign traces: OOD calibration and Laplace diagnostics --------------------------------


class CampaignTrace(NamedTuple):
    """Per observation t = 1..T of a batch of campaigns ``[B, T]``."""

    entropy: jax.Array  # Laplace entropy after absorbing y_t
    consecutive_kl: jax.Array  # KL(b_t || b_{t-1}) of the Laplace belief
    simple_regret: jax.Array  # raw optimum minus the best noise-free value so far
    vrnn_entropy: jax.Array  # the same two diagnostics of the learned VRNN belief head
    vrnn_kl: jax.Array
    action: jax.Array  # [B, T, A] the frame points the policy chose
    outcome: jax.Array  # [B, T] what it observed there (standardised)


def trace_campaigns(
    agent: RL2Agent, family: TaskFamily, campaigns: Campaigns, optimum: jax.Array, key: jax.Array
) -> CampaignTrace:
    """Run the agent's policy on ``campaigns`` of ``family`` (the training frame, or another
    prior's for out-of-distribution campaigns) and replay them through ``update``."""
    traj = rollout(agent.config, family, agent.params, key, campaigns)
    per_group = traj.reward.shape[0] // len(family.groups)
    hyper = jax.tree.map(
        lambda *x: jnp.concatenate(x),
        *[
            jax.vmap(lambda b, g=g: agent.planning.initial(agent.params, g, b))(
                campaigns.best_found[i * per_group : (i + 1) * per_group]
            )
            for i, g in enumerate(family.groups)
        ],
    )
    lap = laplace.init(
        agent.window, agent._input_dim, agent.net.config.latent_dim, agent.prior_precision
    )
    lap = jax.tree.map(lambda x: jnp.broadcast_to(x, (traj.reward.shape[0], *x.shape)), lap)
    update = jax.vmap(agent._absorb_fn, (None, 0, 0, 0, 0))

    def one_step(loop, inputs):
        hyper, lap = loop
        action, outcome = inputs
        new, new_lap = update(agent.params, hyper, lap, action, outcome)
        current = laplace.GaussianBelief(new.belief.mean, new_lap.precision)
        previous = laplace.GaussianBelief(hyper.belief.mean, lap.precision)
        entropy = jax.vmap(laplace.entropy)(current)
        kl = jax.vmap(laplace.kl_divergence)(current, previous)
        learned = (gaussian_entropy(new.belief), gaussian_kl(new.belief, hyper.belief))
        return (new, new_lap), (entropy, kl, *learned)

    time_major = (jnp.swapaxes(traj.action, 0, 1), jnp.swapaxes(traj.outcome, 0, 1))
    _, (entropy, kl, vrnn_entropy, vrnn_kl) = jax.lax.scan(one_step, (hyper, lap), time_major)
    regret = optimum[:, None] - jax.lax.cummax(traj.true_value, axis=1)
    outcome = traj.outcome.reshape(traj.reward.shape)
    return CampaignTrace(entropy.T, kl.T, regret, vrnn_entropy.T, vrnn_kl.T, traj.action, outcome)


def outcome_reference(agent: RL2Agent, per_group: int = 128, seed: int = 20_001) -> dict:
    """The outcome reference of ``agents.outcome_scale``: the policy's own standardised
    outcomes on held-out campaigns (reward modes drawn at random, as in training)."""
    from agents.training.rl2 import held_out_campaigns

    held_out = held_out_campaigns(agent.family, seed, per_group)
    run = jax.jit(rollout, static_argnums=(0, 1))
    traj = run(agent.config, agent.family, agent.params, jax.random.key(seed), held_out.campaigns)
    best_found = np.asarray(held_out.campaigns.best_found)
    cells = [
        (g.prior, g.size, "best_found" if best_found[i * per_group + j] else "cumulative")
        for i, g in enumerate(agent.family.groups)
        for j in range(per_group)
    ]
    outcome = np.asarray(traj.outcome).reshape(traj.reward.shape)
    groups = outcome_scale.reference_table(outcome, cells)
    return {"groups": groups, "tasks": per_group, "seed": seed}


def calibrate(
    checkpoint: Path = CHECKPOINT, per_group: int = 32, seed: int = 20_000, data_scaled=False
) -> dict:
    """Write the OOD statistics of in-prior held-out campaigns into the model card, and where
    ``data_scaled`` the outcome reference (from four times as many campaigns)."""
    from agents.training.rl2 import held_out_campaigns

    agent = RL2Agent(checkpoint)
    held_out = held_out_campaigns(agent.family, seed, per_group)
    trace = jax.jit(trace_campaigns, static_argnums=(0, 1))(
        agent, agent.family, held_out.campaigns, held_out.optimum, jax.random.key(seed)
    )
    scales = ood.training_lengthscales(agent.family)
    statistics = ood.statistics(np.asarray(trace.action), np.asarray(trace.outcome), scales)
    statistics |= {"campaigns": int(trace.outcome.shape[0]), "seed": seed}
    card_path = Path(checkpoint).with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["ood_statistics"] = statistics
    if data_scaled:
        card["outcome_reference"] = outcome_reference(agent, 4 * per_group)
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return statistics


if __name__ == "__main__":
    print(json.dumps(calibrate(), indent=2))
