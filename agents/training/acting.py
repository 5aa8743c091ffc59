"""Acting from hyper-states: belief-SMC planning (or the bare policy prior), held-out
regret, and the bandit belief's gap to the exact posterior. Shared by training, evaluation
and the hosted agents."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from agents import outcome_scale
from agents.planning.smc import SMCConfig, run_smc
from agents.training.belief_model import BeliefPlanning, HyperState
from agents.training.tasks import Group, TaskFamily, reward_for, standardise
from simulators import bandit as bandit_module


class Decision(NamedTuple):
    action: jax.Array  # [N, A] chosen action in the network frame
    atoms: jax.Array  # [N, K, A] root atoms of qhat*
    probs: jax.Array  # [N, K] qhat* over the atoms
    value: jax.Array  # [N] planner value estimate (the value-target ingredient)


def act(
    planning: BeliefPlanning,
    smc: SMCConfig,
    params,
    key: jax.Array,
    hyper: HyperState,
    *,
    search: bool = True,
    greedy: bool = False,
) -> Decision:
    """Decide for a batch [N] of hyper-states. ``search=False`` samples the policy prior
    (K atoms, uniform weights); ``greedy`` takes ``planning.decision``, else samples an atom."""
    n = hyper.features.t.shape[0]
    plan_key, pick_key = jax.random.split(key)
    keys = jax.random.split(plan_key, n)
    if search:
        plan = functools.partial(run_smc, model=planning.model, config=smc)
        out = jax.vmap(plan, (None, 0, 0))(params, keys, hyper)
        atoms, probs, value = out.root_actions, out.root_probs, out.value_target
    else:
        sample = jax.vmap(planning.model.sample_actions, (None, 0, 0, None))
        atoms = sample(params, keys, hyper, smc.num_particles)
        probs = jnp.full(atoms.shape[:2], 1.0 / smc.num_particles)
        value = jax.vmap(planning.model.value, (None, 0))(params, hyper)
    if greedy:
        chosen = jax.vmap(planning.decision)(atoms, probs)
    else:
        pick = jax.random.categorical(pick_key, jnp.log(probs + 1e-30))
        chosen = jnp.take_along_axis(atoms, pick.reshape((n,) + (1,) * (atoms.ndim - 1)), 1)
        chosen = chosen[:, 0]
    to_vec = jax.vmap(planning.action_vector)
    return Decision(to_vec(chosen), jax.vmap(to_vec)(atoms), probs, value)


def data_frame(frame_reference: jax.Array, mask, best_found, outcomes, real):
    """``(shift, scale)`` of the hosted data frame (``outcome_scale.campaign_frame``) for
    standardised ``outcomes`` [T] observed where ``real``, from ``frame_reference``
    [A + 1, 2, 2, T] (the card's reference per campaign size and ``best_found``)."""
    reference = frame_reference[jnp.sum(mask).astype(jnp.int32), best_found.astype(jnp.int32)]
    statistics = {"mean": reference[0], "std": reference[1]}
    return outcome_scale.campaign_frame(outcomes, statistics, 0.0, 1.0, real=real, xp=jnp)


def hosted_hyper(planning: BeliefPlanning, params, frame_reference, start: HyperState, history):
    """The hyper-state the hosted agent acts on after ``history`` (left-padded actions [T, A],
    standardised outcomes [T], count): the history in its data frame, replayed from the fresh
    hyper-state ``start`` (as ``outcome_scale.CampaignScaling`` does)."""
    actions, outcomes, count = history
    real = jnp.arange(outcomes.shape[0]) >= outcomes.shape[0] - count
    features = start.features
    shift, scale = data_frame(frame_reference, features.mask, features.best_found, outcomes, real)
    framed = jnp.where(real, (outcomes - shift) / scale, 0.0)
    return planning.absorb_history(params, start, actions, framed, count)[0]


class Regret(NamedTuple):
    """Per campaign [C] (groups x modes x tasks, in ``campaign_cells`` order)."""

    simple: jax.Array  # [C, T] best value - best noise-free value found so far (raw units)
    cumulative: jax.Array  # [C, T] running sum of instant regrets (raw units)
    reward: jax.Array  # [C] return in the agent's reward units
    outcome: jax.Array  # [C, T] the standardised outcomes observed


def campaign_cells(family: TaskFamily, modes: tuple[str, ...]) -> list[tuple[Group, str]]:
    return [(group, mode) for group in family.groups for mode in modes]


def _campaigns(planning, family, params, modes, task_keys, key, policy, frame_reference=None):
    """Run one ``horizon``-step campaign per (group, mode, task key) in one scan, acting with
    ``policy(key, hyper) -> action_vec [C, A]``; returns per-step raw values, standardised
    outcomes, the hyper-states absorbed in the prior's units, and the best values. With a
    ``frame_reference`` the policy acts on the hyper-states of the hosted data frame."""
    cells = campaign_cells(family, modes)
    n = task_keys.shape[0]
    tasks, hypers, best_values = [], [], []
    for group, mode in cells:
        group_tasks = jax.vmap(group.env.sample_task)(task_keys)
        tasks.append(group_tasks)
        best_values.append(jax.vmap(group.best_outcome)(group_tasks))
        best_found = float(mode == "best_found")
        hypers.append(
            jax.vmap(lambda _, g=group, b=best_found: planning.initial(params, g, b))(jnp.arange(n))
        )
    hyper = jax.tree.map(lambda *x: jnp.concatenate(x), *hypers)
    env_states = [
        jax.vmap(group.env.reset)(jax.random.split(key, n), t)[0]
        for (group, _), t in zip(cells, tasks, strict=True)
    ]

    # Acting in the data frame replays the history (left-padded) from the fresh hyper-states.
    starts, campaigns = hyper, hyper.features.t.shape[0]
    history = None
    if frame_reference is not None:
        history = (
            jnp.zeros((campaigns, family.horizon, family.action_dim)),
            jnp.zeros((campaigns, family.horizon)),
            jnp.array(0, jnp.int32),
        )
    hosted = jax.vmap(
        lambda start, actions, outcomes, count: hosted_hyper(
            planning, params, frame_reference, start, (actions, outcomes, count)
        ),
        (0, 0, 0, None),
    )

    def one_step(carry, step_key):
        hyper, env_states, history = carry
        act_key, env_key = jax.random.split(step_key)
        action = policy(act_key, hyper if history is None else hosted(starts, *history))
        outcomes, values, new_states = [], [], []
        for c, (group, _) in enumerate(cells):
            mine = action[c * n : (c + 1) * n]
            state, timestep = jax.vmap(group.env.step)(
                jax.random.split(jax.random.fold_in(env_key, c), n),
                env_states[c],
                jax.vmap(group.env_action)(mine),
                tasks[c],
            )
            new_states.append(state)
            outcomes.append(standardise(group, timestep.observation[:, 0]))
            values.append(jax.vmap(group.mean_outcome)(tasks[c], mine))
        outcome = jnp.concatenate(outcomes)
        absorbed = jax.vmap(planning.absorb, (None, 0, 0, 0))(params, hyper, action, outcome)
        if history is not None:
            past_actions, past_outcomes, count = history
            history = (
                jnp.concatenate([past_actions[:, 1:], action[:, None]], axis=1),
                jnp.concatenate([past_outcomes[:, 1:], outcome[:, None]], axis=1),
                count + 1,
            )
        carry = (absorbed, new_states, history)
        return carry, (jnp.concatenate(values), outcome, action, hyper)

    steps = jax.random.split(key, family.horizon)
    _, (values, outcomes, actions, acted_on) = jax.lax.scan(
        one_step, (hyper, env_states, history), steps
    )
    return values.T, outcomes.T, actions, acted_on, jnp.concatenate(best_values)


@functools.partial(jax.jit, static_argnames=("planning", "smc", "modes", "search", "greedy"))
def held_out_regret(
    planning: BeliefPlanning,
    smc: SMCConfig,
    params,
    task_keys: jax.Array,
    key: jax.Array,
    *,
    modes: tuple[str, ...],
    search: bool = True,
    greedy: bool = True,
    frame_reference: jax.Array | None = None,
) -> Regret:
    """One campaign per task key [n] for every group and reward mode, acting as the hosted
    agent does (belief-SMC, ``planning.decision`` when ``greedy``; in its data frame when
    given the ``frame_reference``)."""

    def policy(act_key, hyper):
        return act(planning, smc, params, act_key, hyper, search=search, greedy=greedy).action

    family = planning.family
    values, outcomes, _, acted_on, best = _campaigns(
        planning, family, params, modes, task_keys, key, policy, frame_reference
    )
    rewards = jax.vmap(jax.vmap(reward_for))(acted_on.features, outcomes.T)
    simple = best[:, None] - jax.lax.cummax(values, axis=1)
    cumulative = jnp.cumsum(best[:, None] - values, axis=1)
    return Regret(simple, cumulative, rewards.sum(axis=0), outcomes)


@functools.partial(jax.jit, static_argnames=("planning", "samples"))
def bandit_belief_gap(
    planning: BeliefPlanning, params, task_keys: jax.Array, key: jax.Array, samples: int = 16
) -> jax.Array:
    """Mean absolute gap [G, T] between the learned predictive P(y = 1 | arm, history) and the
    exact Beta(1, 1) posterior predictive (successes + 1) / (pulls + 2), averaged over the
    arms of each group and one campaign per task key, before each of the ``horizon`` pulls.
    Arms are pulled uniformly at random, so every arm's history is probed."""
    family = planning.family
    n, arms = task_keys.shape[0], family.action_dim
    one_hots = jnp.eye(arms)

    def predictive(hyper, pred_key):
        keys = jax.random.split(pred_key, arms)
        moments = functools.partial(planning.predictive_moments, samples=samples)
        return jax.vmap(moments, (None, 0, None, 0))(params, keys, hyper, one_hots)[0]

    gaps = []
    for g, group in enumerate(family.groups):
        tasks = jax.vmap(group.env.sample_task)(task_keys)
        probability = jax.vmap(bandit_module.arm_means)(tasks)  # [n, k]
        hyper = jax.vmap(lambda _, g=group: planning.initial(params, g, 0.0))(jnp.arange(n))
        mask = group.mask(arms)

        def one_step(carry, step_key, group=group, probability=probability, mask=mask):
            hyper, successes, pulls = carry
            arm_key, outcome_key, pred_key = jax.random.split(step_key, 3)
            exact = (successes + 1.0) / (pulls + 2.0)
            learned = jax.vmap(predictive)(hyper, jax.random.split(pred_key, n))
            gap = jnp.sum(jnp.abs(learned - exact) * mask, axis=-1) / group.size
            arm = jax.random.randint(arm_key, (n,), 0, group.size)
            outcome = jax.random.bernoulli(outcome_key, probability[jnp.arange(n), arm])
            pulled = jax.nn.one_hot(arm, arms)
            outcome = outcome.astype(jnp.float32)
            hyper = jax.vmap(planning.absorb, (None, 0, 0, 0))(params, hyper, pulled, outcome)
            return (hyper, successes + pulled * outcome[:, None], pulls + pulled), gap.mean()

        counts = jnp.zeros((n, arms))
        steps = jax.random.split(jax.random.fold_in(key, g), family.horizon)
        gaps.append(jax.lax.scan(one_step, (hyper, counts, counts), steps)[1])
    return jnp.stack(gaps)


OOD_WINDOW = 5  # recent observations the predictive-NLL OOD score averages over


class Surprise(NamedTuple):
    """Policy campaigns [C, T] and how surprising each outcome was to the belief."""

    nll: jax.Array  # predictive NLL of each outcome under the belief held just before it
    action: jax.Array  # [C, T, A] network actions (frame points, padded)
    outcome: jax.Array  # standardised outcomes


@functools.partial(jax.jit, static_argnames=("planning", "smc"))
def surprise(planning: BeliefPlanning, smc: SMCConfig, params, task_keys, key) -> Surprise:
    """Campaigns (cumulative mode, every group) that act with the policy prior (cheap, no
    search), with the predictive NLL of each outcome."""

    def policy(act_key, hyper):
        return act(planning, smc, params, act_key, hyper, search=False).action

    _, outcomes, actions, acted_on, _ = _campaigns(
        planning, planning.family, params, ("cumulative",), task_keys, key, policy
    )

    def step_nll(step_key, hyper, action, outcome):
        keys = jax.random.split(step_key, outcome.shape[0])
        log_prob = jax.vmap(planning.predictive_log_prob, (None, 0, 0, 0, 0))
        return -log_prob(params, keys, hyper, action, outcome)

    keys = jax.random.split(key, outcomes.shape[1])
    nll = jax.vmap(step_nll)(keys, acted_on, actions, outcomes.T).T
    return Surprise(nll, jnp.swapaxes(actions, 0, 1), outcomes)


def windowed_mean(nll: jax.Array, window: int = OOD_WINDOW) -> jax.Array:
    """Mean of the last ``window`` values at every step [..., T] (fewer at the start)."""
    total = jnp.cumsum(nll, axis=-1)
    shifted = jnp.concatenate(
        [jnp.zeros(nll.shape[:-1] + (window,)), total[..., :-window]], axis=-1
    )
    count = jnp.minimum(jnp.arange(1, nll.shape[-1] + 1), window)
    return (total - shifted) / count
