"""VariBAsED (source Alg. 4): act with belief-SMC, store, and fit the loss of Eq. 4.11.

One outer iteration (``iterate``, one jit call) does:

1. ``rollout``: ``unroll`` steps of every parallel environment (vmapped simulators, one
   vmap per group of the ``TaskFamily``). At each step the planner runs from the current
   hyper-state ``(s_t, phi_t)``, the action is a sample of its root policy ``qhat*`` (or,
   with probability ``explore``, a uniform action), the simulator answers, and ``phi``
   absorbs the outcome. A finished task is replaced by a fresh one and only then is the
   belief reset.
2. TD(lambda) returns over the segment (bootstrapped with the planner values), mixed with
   the planner's own value estimate, become the value targets; the segment, with the
   cached carries, goes into the circular buffer.
3. ``updates_per_iteration`` AdamW steps on windows of ``burn_in + unroll_window +
   decode_window - 1`` consecutive transitions, each unrolled from its cached carry (a
   window that starts at a task start, as every window does when ``unroll`` equals the
   horizon and the buffer holds one segment, is encoded from the reset, not the cache).

The loss of one window (``window_loss``), at the ``unroll_window`` positions after the
burn-in, is Eq. 4.11:
``c_v/2 (Vhat - V(s, sg[M]))^2 - c_pi sum_k qhat_k log pi(a_k | s, sg[M])
- c_b [sum_{decode} log p(y | s, a, M) - kl KL(b_t || b_prior)]``
with ``M ~ b_q(phi_t)`` reparameterised, ``b_prior`` the belief of the cached carry (or the
standard normal once the window crossed a task start), and the decoded transitions those of
the same task from ``t`` on (so the decoders learn the predictive the planner uses).

The ELBO decodes outcomes only, where Eq. 4.11 also decodes next states and actions: here the
state (step, best so far, mode, mask) is task-independent and advanced exactly by
``tasks.advance``, and the actions are the agent's own choices from the history, so neither
carries information about ``M``. Decoding them only added gradient noise into the belief
(the deterministic state term, with its log-std at the clip floor, dominated the loss); the
bandit belief trained with them predicted ~0.47 for every arm and history.

Beyond Eq. 4.11, with ``query_points`` > 0 the ELBO also decodes, at every position, that
many uniform designs of the same task measured when the agent acted there (weight
``query_coef``), so the belief is fitted across the design space and not only on the agent's
path.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax

from agents.networks.heads import (
    Gaussian,
    box_log_prob,
    categorical_log_prob,
    gaussian_kl,
    gaussian_log_prob,
    gaussian_sample,
    masked_logits,
)
from agents.networks.model import (
    BeliefAgentNet,
    NetworkConfig,
    init_params,
    initial_carry,
    memories,
)
from agents.networks.sequence import Carry
from agents.planning.smc import SMCConfig
from agents.training import buffer as replay
from agents.training.acting import act, data_frame
from agents.training.belief_model import BeliefPlanning, HyperState
from agents.training.schedules import cosine_decay
from agents.training.tasks import (
    TaskFamily,
    advance,
    feature_mask,
    feature_vector,
    initial_features,
    reward_for,
    standardise,
)


@dataclass(frozen=True)
class VariBAsEDConfig:
    """Defaults follow source Table 4.1, scaled down where a CPU cannot afford it."""

    envs_per_group: int = 2
    unroll: int = 20  # env steps per iteration (Table 4.1: 64)
    updates_per_iteration: int = 8  # (Table 4.1: 32)
    batch_windows: int = 64  # windows per update (Table 4.1: 1024 transitions)
    burn_in: int = 8
    unroll_window: int = 4
    decode_window: int = 4
    buffer_age: int = 16  # buffer = age x envs x unroll (App. 4.C.3)
    particles: int = 16
    depth: int = 2
    resampling_period: int = 2
    temperature: float = 0.1
    td_lambda: float = 1.0
    planner_value_mix: float = 0.5  # weight of the planner's value in the value target
    value_coef: float = 0.5
    policy_coef: float = 1.0
    entropy_coef: float = 3e-4
    belief_coef: float = 1.0
    kl_coef: float = 0.01
    elbo_samples: int = 4  # (source: 10)
    learning_rate: float = 3e-3
    # Cosine decay of the learning rate to ``final_learning_fraction`` of it over this many
    # optimiser updates (0: constant). A constant 3e-3 leaves the belief's predictive noisy.
    decay_updates: int = 0
    final_learning_fraction: float = 0.1
    weight_decay: float = 1e-6
    acting: Literal["planner", "prior"] = "planner"  # "prior": sample pi (no search)
    # Behaviour: with this probability a uniform action of the task's frame replaces the
    # sample of qhat*, so the belief also sees outcomes of actions the policy has given up.
    explore: float = 0.0
    # With ``decay_updates``, ``explore`` follows the same cosine down to this fraction of
    # it (1: constant), so the late data comes from the policy the agent is evaluated with.
    final_explore_fraction: float = 1.0
    # Training in the hosted data frame (``reframed``): outcomes after the frame's ones are
    # capped at this many reference spreads in the loss.
    frame_target_limit: float = 10.0
    # Global predictive: at every step, this many uniform designs of the task are also
    # measured (never acted on) and the ELBO decodes them from the belief, weighted by
    # ``query_coef``. On-path decoding alone fits the outcome decoder only where the agent
    # acts. The shipped varibased was fine-tuned with 8: held-out regret 26.0 on average at
    # iterations 2000-3250, against 27.1 for the same fine-tune without them (one seed each).
    query_points: int = 0
    # Raised to 2 or 4 in the shipped varibased's cooldown, the held-out regret tied 1's
    # (``benchmarks.checkpoints``, 128 tasks per cell, mean over cells -0.07 and -0.10, 99%
    # intervals about +-0.37).
    query_coef: float = 1.0

    @property
    def window(self) -> int:
        return self.burn_in + self.unroll_window + self.decode_window - 1

    def smc(self) -> SMCConfig:
        return SMCConfig(
            num_particles=self.particles,
            depth=self.depth,
            resampling_period=self.resampling_period,
            temperature=self.temperature,
            discount=1.0,
            message_passing=True,
        )


class Transition(NamedTuple):
    """One env step of one stream, with what produced the belief it acted on."""

    reset: jax.Array  # the step's input starts a new task
    input_action: jax.Array  # [A] a_{t-1} (zeros after a reset)
    input_outcome: jax.Array  # y_{t-1}
    features: jax.Array  # [S] s_t
    carry: Carry  # cached carry before this step's input
    prior: Gaussian  # belief of that cached carry (standard normal after a reset)
    action: jax.Array  # [A] a_t in the network frame
    outcome: jax.Array  # y_t, standardised
    reward: jax.Array
    task_end: jax.Array
    atoms: jax.Array  # [K, A] root atoms of qhat*
    probs: jax.Array  # [K] qhat* over the atoms
    planner_value: jax.Array
    query_action: jax.Array  # [Q, A] uniform designs of the same task (``query_points``)
    query_outcome: jax.Array  # [Q] their standardised outcomes
    value_target: jax.Array  # filled after the segment


class StepInput(NamedTuple):
    """What the sequence model consumed to reach the current hyper-state."""

    reset: jax.Array
    action: jax.Array
    outcome: jax.Array
    features: jax.Array
    carry: Carry
    prior: Gaussian


class Streams(NamedTuple):
    tasks: tuple  # per group, leaves [envs_per_group, ...]
    env_states: tuple
    hyper: HyperState  # [N]
    last_input: StepInput  # [N]


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    streams: Streams
    buffer: replay.Buffer
    key: jax.Array
    iteration: jax.Array  # int32


class Metrics(NamedTuple):
    loss: jax.Array
    value_loss: jax.Array
    policy_loss: jax.Array
    log_likelihood: jax.Array
    kl: jax.Array
    mean_reward: jax.Array


def standard_normal(latent_dim: int) -> Gaussian:
    zeros = jnp.zeros((latent_dim,), jnp.float32)
    return Gaussian(zeros, zeros)


def learning_rate_schedule(config: VariBAsEDConfig) -> optax.Schedule:
    return cosine_decay(config.learning_rate, config.decay_updates, config.final_learning_fraction)


def explore_schedule(config: VariBAsEDConfig) -> optax.Schedule:
    """The exploration probability after a given number of optimiser updates."""
    return cosine_decay(config.explore, config.decay_updates, config.final_explore_fraction)


def parallel_envs(config: VariBAsEDConfig, family: TaskFamily) -> int:
    """Task streams run side by side: ``envs_per_group`` for each group of the family (one
    iteration takes ``unroll`` steps in each)."""
    return config.envs_per_group * len(family.groups)


class VariBAsED:
    """The training algorithm for one (network config, task family, training config)."""

    def __init__(
        self,
        net_config: NetworkConfig,
        family: TaskFamily,
        config: VariBAsEDConfig,
        frame_reference: jax.Array | None = None,
    ):
        """``frame_reference`` [A + 1, 2, 2, T] (size, best_found, mean/std, n), when given,
        trains under the hosted data frame (``reframed``)."""
        self.net_config, self.family, self.config = net_config, family, config
        if frame_reference is not None and not (
            config.window == config.unroll == family.horizon and config.buffer_age == 1
        ):
            raise ValueError("the hosted frame needs windows that are whole tasks")
        self.frame_reference = frame_reference
        self.net = BeliefAgentNet(net_config)
        self.planning = BeliefPlanning(self.net, family)
        self.optimizer = optax.chain(
            optax.clip(1.0),
            optax.clip_by_global_norm(1.0),
            optax.adamw(learning_rate_schedule(config), weight_decay=config.weight_decay),
        )
        self.num_envs = parallel_envs(config, family)
        self.iterate = jax.jit(self._iterate)
        self.init = jax.jit(self._init)

    # --- task streams ---------------------------------------------------------------
    def _fresh(self, params, key, group):
        """Fresh tasks, env states and hyper-states for one group's streams."""
        n = self.config.envs_per_group
        task_key, reset_key, mode_key = jax.random.split(key, 3)
        tasks = jax.vmap(group.env.sample_task)(jax.random.split(task_key, n))
        env_states, _ = jax.vmap(group.env.reset)(jax.random.split(reset_key, n), tasks)
        best_found = self._sample_modes(mode_key, n)
        hyper = jax.vmap(lambda b: self.planning.initial(params, group, b))(best_found)
        return tasks, env_states, hyper

    def _sample_modes(self, key, n):
        modes = self.family.reward_modes
        if len(modes) == 1:
            return jnp.full((n,), float(modes[0] == "best_found"))
        return jax.random.bernoulli(key, 0.5, (n,)).astype(jnp.float32)

    def _reset_input(self, hyper: HyperState) -> StepInput:
        n = hyper.features.t.shape[0]
        latent = self.net_config.latent_dim
        carry = jax.tree.map(
            lambda c: jnp.broadcast_to(c, (n,) + c.shape), initial_carry(self.net_config)
        )
        return StepInput(
            jnp.ones((n,), bool),
            jnp.zeros((n, self.family.action_dim)),
            jnp.zeros((n,)),
            jax.vmap(lambda f: feature_vector(f, self.family))(hyper.features),
            carry,
            Gaussian(jnp.zeros((n, latent)), jnp.zeros((n, latent))),
        )

    def init_streams(self, params, key) -> Streams:
        keys = jax.random.split(key, len(self.family.groups))
        fresh = [self._fresh(params, k, g) for k, g in zip(keys, self.family.groups, strict=True)]
        tasks, env_states, hypers = zip(*fresh, strict=True)
        hyper = jax.tree.map(lambda *x: jnp.concatenate(x), *hypers)
        return Streams(tuple(tasks), tuple(env_states), hyper, self._reset_input(hyper))

    def _init(self, key: jax.Array) -> TrainState:
        param_key, stream_key, state_key = jax.random.split(key, 3)
        params = init_params(self.net_config, param_key)
        streams = self.init_streams(params, stream_key)
        example = self._example_transition(streams)
        capacity = self.config.buffer_age * self.config.unroll
        buffer = replay.empty(example, self.num_envs, capacity)
        return TrainState(
            params, self.optimizer.init(params), streams, buffer, state_key, jnp.array(0, jnp.int32)
        )

    def _example_transition(self, streams: Streams) -> Transition:
        one = jax.tree.map(lambda x: x[0], streams.last_input)
        k, a, q = self.config.particles, self.family.action_dim, self.config.query_points
        zero = jnp.zeros(())
        return Transition(
            one.reset,
            one.action,
            one.outcome,
            one.features,
            one.carry,
            one.prior,
            jnp.zeros((a,)),
            zero,
            zero,
            jnp.array(False),
            jnp.zeros((k, a)),
            jnp.zeros((k,)),
            zero,
            jnp.zeros((q, a)),
            jnp.zeros((q,)),
            zero,
        )

    # --- acting -----------------------------------------------------------------------
    def _uniform(self, key, mask):
        """A uniform action of each stream's frame: mask [N, A] -> [N, A]."""
        if self.family.action_kind == "box":
            return jax.random.uniform(key, mask.shape) * mask
        arms = jax.random.categorical(key, masked_logits(jnp.zeros_like(mask), mask))
        return jax.nn.one_hot(arms, self.family.action_dim)

    def _explore(self, key, action_vec, mask, explore):
        """Replace each stream's action [N, A] by a uniform one with probability ``explore``."""
        coin_key, action_key = jax.random.split(key)
        replace = jax.random.bernoulli(coin_key, explore, (action_vec.shape[0], 1))
        return jnp.where(replace, self._uniform(action_key, mask), action_vec)

    def _env_step(self, key, streams: Streams, action_vec):
        """Step every group's simulators: standardised outcomes [N] and the new env states."""
        n = self.config.envs_per_group
        outcomes, new_states = [], []
        for g, group in enumerate(self.family.groups):
            keys = jax.random.split(jax.random.fold_in(key, g), n)
            state, outcome = self._measure(
                group,
                keys,
                streams.env_states[g],
                action_vec[g * n : (g + 1) * n],
                streams.tasks[g],
            )
            outcomes.append(outcome)
            new_states.append(state)
        return jnp.concatenate(outcomes), tuple(new_states)

    def _measure(self, group, keys, env_states, action_vec, tasks):
        """One group's simulator step: new states and standardised outcomes [n]."""
        actions = jax.vmap(group.env_action)(action_vec)
        state, timestep = jax.vmap(group.env.step)(keys, env_states, actions, tasks)
        return state, standardise(group, timestep.observation[:, 0])

    def _queries(self, key, streams: Streams):
        """``query_points`` uniform designs of every stream's task and their outcomes
        ([N, Q, A], [N, Q]); the env states stay as they were (nothing is acted on)."""
        n, q = self.config.envs_per_group, self.config.query_points
        mask = streams.hyper.features.mask
        if q == 0:
            return jnp.zeros((mask.shape[0], 0, mask.shape[1])), jnp.zeros((mask.shape[0], 0))
        actions = jax.vmap(self._uniform, (0, None), 1)(jax.random.split(key, q), mask)
        outcomes = []
        for g, group in enumerate(self.family.groups):
            rows = slice(g * n, (g + 1) * n)
            keys = jax.random.split(jax.random.fold_in(key, g), (q, n))
            measure = jax.vmap(partial(self._measure, group), (0, None, 1, None), (0, 1))
            outcomes.append(
                measure(keys, streams.env_states[g], actions[rows], streams.tasks[g])[1]
            )
        return actions, jnp.concatenate(outcomes)

    def _advance_streams(self, params, key, streams: Streams, action_vec, outcome):
        """Absorb the outcomes; streams whose task ended restart on a fresh task."""
        hyper = streams.hyper
        absorbed = jax.vmap(self.planning.absorb, (None, 0, 0, 0))(
            params, hyper, action_vec, outcome
        )
        task_end = absorbed.features.t >= self.family.horizon
        keys = jax.random.split(key, len(self.family.groups))
        fresh = [self._fresh(params, k, g) for k, g in zip(keys, self.family.groups, strict=True)]
        tasks, env_states, hypers = zip(*fresh, strict=True)
        fresh_hyper = jax.tree.map(lambda *x: jnp.concatenate(x), *hypers)
        n = self.config.envs_per_group

        def choose(new, old, ended):
            shape = (-1,) + (1,) * (new.ndim - 1)
            return jnp.where(ended.reshape(shape), new, old)

        ended_by_group = [task_end[g * n : (g + 1) * n] for g in range(len(self.family.groups))]
        pick = lambda new, old, ended: jax.tree.map(lambda a, b: choose(a, b, ended), new, old)  # noqa: E731
        new_tasks = tuple(map(pick, tasks, streams.tasks, ended_by_group))
        new_env_states = tuple(map(pick, env_states, streams.env_states, ended_by_group))
        next_hyper = pick(fresh_hyper, absorbed, task_end)
        continued = StepInput(
            jnp.zeros_like(task_end),
            action_vec,
            outcome,
            jax.vmap(lambda f: feature_vector(f, self.family))(absorbed.features),
            hyper.carry,
            hyper.belief,
        )
        last_input = pick(self._reset_input(fresh_hyper), continued, task_end)
        return Streams(new_tasks, new_env_states, next_hyper, last_input), absorbed, task_end

    def rollout(self, params, key, streams: Streams, explore):
        """``unroll`` steps of all streams, a uniform action replacing the planner's with
        probability ``explore``: (streams, transitions [N, U], bootstrap [N])."""

        def one_step(streams, step_key):
            act_key, explore_key, env_key, fresh_key = jax.random.split(step_key, 4)
            decision = act(
                self.planning,
                self.config.smc(),
                params,
                act_key,
                streams.hyper,
                search=self.config.acting == "planner",
            )
            action_vec, atoms, probs, value = decision
            action_vec = self._explore(
                explore_key, action_vec, streams.hyper.features.mask, explore
            )
            query_action, query_outcome = self._queries(jax.random.fold_in(step_key, 1), streams)
            outcome, env_states = self._env_step(env_key, streams, action_vec)
            reward = jax.vmap(reward_for)(streams.hyper.features, outcome)
            streams_after = streams._replace(env_states=env_states)
            new_streams, _, task_end = self._advance_streams(
                params, fresh_key, streams_after, action_vec, outcome
            )
            last = streams.last_input
            transition = Transition(
                last.reset,
                last.action,
                last.outcome,
                last.features,
                last.carry,
                last.prior,
                action_vec,
                outcome,
                reward,
                task_end,
                atoms,
                probs,
                value,
                query_action,
                query_outcome,
                jnp.zeros_like(value),
            )
            return new_streams, transition

        keys = jax.random.split(key, self.config.unroll)
        streams, transitions = jax.lax.scan(one_step, streams, keys)
        bootstrap = jax.vmap(self.planning.model.value, (None, 0))(params, streams.hyper)
        transitions = transitions._replace(value_target=self._value_targets(transitions, bootstrap))
        return streams, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), transitions)

    def _value_targets(self, transitions: Transition, bootstrap: jax.Array) -> jax.Array:
        """TD(lambda) returns [U, N] (no bootstrapping across task ends), mixed with the
        planner's value at each step."""
        lam, mix = self.config.td_lambda, self.config.planner_value_mix
        next_values = jnp.concatenate([transitions.planner_value[1:], bootstrap[None]])

        def backward(future, inputs):
            reward, ended, next_value = inputs
            ret = reward + jnp.where(ended, 0.0, (1 - lam) * next_value + lam * future)
            return ret, ret

        _, returns = jax.lax.scan(
            backward,
            bootstrap,
            (transitions.reward, transitions.task_end, next_values),
            reverse=True,
        )
        return mix * transitions.planner_value + (1 - mix) * returns

    # --- loss -------------------------------------------------------------------------
    def _policy_log_prob(self, params, latent, features, action):
        dist = self.net.apply(params, latent, features, method="policy")
        mask = feature_mask(features, self.family)
        if self.family.action_kind == "box":
            return box_log_prob(dist, action, mask)
        return categorical_log_prob(dist, mask, action)

    def _policy_entropy(self, params, latent, features):
        dist = self.net.apply(params, latent, features, method="policy")
        if self.family.action_kind == "box":
            return jnp.sum(dist.log_std * feature_mask(features, self.family))
        log_p = jax.nn.log_softmax(masked_logits(dist, feature_mask(features, self.family)))
        return -jnp.sum(jnp.exp(log_p) * log_p)

    def _outcome_log_prob(self, dist: Gaussian, outcome):
        if self.family.outcome_kind == "bernoulli":
            return -optax.sigmoid_binary_cross_entropy(dist.mean, outcome)
        return gaussian_log_prob(dist, outcome)

    def reframed(self, window: Transition, position) -> Transition:
        """A whole-task window as the hosted agent sees it when it acts at ``position``: every
        outcome in the data frame of the ``position`` outcomes before it
        (``outcome_scale.campaign_frame`` against the card's reference of the campaign's size
        and mode), with the features, rewards and value targets that follow."""
        vector = window.features[0]
        mask, best_found = feature_mask(vector, self.family), vector[2]
        real = jnp.arange(window.outcome.shape[0]) < position
        shift, scale = data_frame(self.frame_reference, mask, best_found, window.outcome, real)
        # What the agent saw is bounded in its frame; later outcomes are not: after two
        # near-equal outcomes (15% of campaigns have scale < 0.1 at n = 2) they land tens of
        # spreads out, and such targets would swamp the loss.
        limit = self.config.frame_target_limit
        outcome, query_outcome = (
            jnp.clip((y - shift) / scale, -limit, limit)
            for y in (window.outcome, window.query_outcome)
        )
        start = initial_features(mask, best_found)

        def step(features, observation):
            action, y = observation
            return advance(features, action, y), (feature_vector(features, self.family), features)

        _, (vectors, before) = jax.lax.scan(step, start, (window.action, outcome))
        rewards = jax.vmap(reward_for)(before, outcome)
        returns = jnp.cumsum(rewards[::-1])[::-1]
        # A cumulative return is affine in the outcomes, so the planner's value (in the
        # prior's units) maps exactly; an improvement return does not, and takes its own.
        remaining = window.outcome.shape[0] - jnp.arange(window.outcome.shape[0])
        bound = remaining * limit  # the most a return of capped outcomes can reach
        planner_value = jnp.clip((window.planner_value - remaining * shift) / scale, -bound, bound)
        mix = self.config.planner_value_mix
        mixed = mix * planner_value + (1 - mix) * returns
        inputs = jnp.concatenate([jnp.zeros((1,)), outcome[:-1]])
        return window._replace(
            input_outcome=inputs,
            outcome=outcome,
            query_outcome=query_outcome,
            features=vectors,
            value_target=jnp.where(best_found > 0, returns, mixed),
        )

    def window_loss(self, params, key, window: Transition):
        cfg = self.config

        def encoded(window):
            """The beliefs over the window and the decoder's memory at each step."""
            start = jax.tree.map(lambda c: c[0], window.carry)
            inputs = (window.input_action, window.input_outcome)
            _, beliefs = self.net.apply(
                params, start, *inputs, window.features, window.reset, method="encode"
            )
            return beliefs, memories(start, *inputs, window.reset)

        stored = encoded(window) if self.frame_reference is None else None

        def seen_at(p):
            """The window, its beliefs and memories as the agent sees them when it acts at
            ``p``."""
            if stored is not None:
                return window, *stored
            seen = self.reframed(window, p)
            return seen, *encoded(seen)

        positions = cfg.burn_in + jnp.arange(cfg.unroll_window)
        task_index = jnp.cumsum(window.reset)  # transitions with equal index share a task
        cached_prior = jax.tree.map(lambda x: x[0], window.prior)
        no_prior = standard_normal(self.net_config.latent_dim)

        def at_position(p, position_key):
            window, beliefs, memory = seen_at(p)
            belief, memory = jax.tree.map(lambda x: x[p], (beliefs, memory))
            latents = gaussian_sample(
                position_key,
                Gaussian(*(jnp.broadcast_to(x, (cfg.elbo_samples,) + x.shape) for x in belief)),
            )
            fixed = jax.lax.stop_gradient(latents[0])
            features = window.features[p]
            value = self.net.apply(params, fixed, features, method="value")
            value_loss = 0.5 * (window.value_target[p] - value) ** 2
            atom_log_probs = jax.vmap(self._policy_log_prob, (None, None, None, 0))(
                params, fixed, features, window.atoms[p]
            )
            policy_loss = -jnp.sum(window.probs[p] * atom_log_probs)
            entropy = self._policy_entropy(params, fixed, features)

            decode = p + jnp.arange(cfg.decode_window)
            same_task = task_index[decode] == task_index[p]

            def decoded_log_likelihood(latent):
                def one(s, a, y):
                    y_dist = self.net.apply(params, latent, s, a, memory, method="outcome")
                    return self._outcome_log_prob(y_dist, y)

                path = (window.features[decode], window.action[decode], window.outcome[decode])
                on_path = jnp.sum(jax.vmap(one)(*path) * same_task)
                # The uniform designs measured at p: the same task, seen from the same state.
                queried = jax.vmap(one, (None, 0, 0))(
                    features, window.query_action[p], window.query_outcome[p]
                )
                return on_path + cfg.query_coef * jnp.sum(queried)

            log_likelihood = jnp.mean(jax.vmap(decoded_log_likelihood)(latents))
            crossed = task_index[p] != task_index[0]
            prior = jax.tree.map(
                lambda a, b: jnp.where(crossed | window.reset[0], a, b), no_prior, cached_prior
            )
            kl = gaussian_kl(belief, prior)
            elbo = log_likelihood - cfg.kl_coef * kl
            loss = (
                cfg.value_coef * value_loss
                + cfg.policy_coef * policy_loss
                - cfg.entropy_coef * entropy
                - cfg.belief_coef * elbo
            )
            return loss, (value_loss, policy_loss, log_likelihood, kl)

        keys = jax.random.split(key, cfg.unroll_window)
        loss, parts = jax.vmap(at_position)(positions, keys)
        return jnp.mean(loss), jax.tree.map(jnp.mean, parts)

    def batch_loss(self, params, key, windows: Transition):
        keys = jax.random.split(key, self.config.batch_windows)
        loss, parts = jax.vmap(self.window_loss, (None, 0, 0))(params, keys, windows)
        return jnp.mean(loss), jax.tree.map(jnp.mean, parts)

    def update(self, params, opt_state, buffer: replay.Buffer, key):
        sample_key, loss_key = jax.random.split(key)
        windows = replay.sample_windows(
            buffer, sample_key, self.config.batch_windows, self.config.window
        )
        (loss, parts), grads = jax.value_and_grad(self.batch_loss, has_aux=True)(
            params, loss_key, windows
        )
        updates, opt_state = self.optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, (loss, *parts)

    # --- one outer iteration (jit) ------------------------------------------------------
    def _iterate(self, state: TrainState) -> tuple[TrainState, Metrics]:
        key, rollout_key, update_key = jax.random.split(state.key, 3)
        updates_so_far = state.iteration * self.config.updates_per_iteration
        explore = explore_schedule(self.config)(updates_so_far)
        streams, segment = self.rollout(state.params, rollout_key, state.streams, explore)
        buffer = replay.write(state.buffer, segment)
        ready = buffer.filled >= self.config.window

        def sgd(carry, step_key):
            params, opt_state = carry
            new_params, new_opt, losses = self.update(params, opt_state, buffer, step_key)
            keep = lambda new, old: jax.tree.map(  # noqa: E731
                lambda a, b: jnp.where(ready, a, b), new, old
            )
            return (keep(new_params, params), keep(new_opt, opt_state)), jnp.stack(losses)

        (params, opt_state), losses = jax.lax.scan(
            sgd,
            (state.params, state.opt_state),
            jax.random.split(update_key, self.config.updates_per_iteration),
        )
        mean = jnp.mean(losses, axis=0)
        metrics = Metrics(*mean, jnp.mean(segment.reward))
        new_state = TrainState(params, opt_state, streams, buffer, key, state.iteration + 1)
        return new_state, metrics
