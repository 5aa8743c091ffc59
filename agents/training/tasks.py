"""The padded, normalised view of the task priors that VariBAsED trains and acts on.

A ``TaskFamily`` is a fixed list of groups, each one simulator of ``simulators.make`` with
static settings (prior, D or k). All groups share one action frame of ``action_dim`` = A
coordinates (D_max box coordinates in [0, 1], or k_max one-hot arms) and one state vector

    features = [t / T, best_so_far, best_found_mode, mask_1 .. mask_A]
               (+ [top, incumbent_1 .. incumbent_A] in a family with ``incumbent``)

so one network and one planner serve every group; the mask says which coordinates (box
dims or arms) the task has. ``top`` is the highest standardised outcome so far in either
reward mode and ``incumbent`` the action that gave it: a policy that has to recall where
its best point was from the sequence model's state alone kept drifting from it (on
validation fourier D=1 tasks its late steps cost 0.3 per step while the incumbent's
simple regret was 0.1). Outcomes enter the network standardised per group
(``(y - outcome_mean) / outcome_std``, statistics of the prior under uniform designs), and
rewards are computed in those units:

- ``cumulative``: ``r = y``;
- ``best_found``: ``r = max(0, y - best)`` with ``best`` starting at 0 (the prior mean), so
  the return telescopes to ``max(0, best_T)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import simulators
from simulators import bandit as bandit_module
from simulators import fourier as fourier_module
from simulators import gp as gp_module

RewardMode = Literal["cumulative", "best_found"]
OutcomeKind = Literal["gaussian", "bernoulli"]
STATIC_FEATURES = 3  # t / T, best so far, mode flag


class Features(NamedTuple):
    """The task-independent part of the state (what the planner's imagined steps update)."""

    t: jax.Array  # int32 interactions so far
    best: jax.Array  # float32 best standardised outcome so far (0 before any)
    best_found: jax.Array  # float32 1.0 in best_found mode
    mask: jax.Array  # [A] float32 active coordinates
    top: jax.Array  # float32 highest standardised outcome so far, either mode (0 before any)
    incumbent: jax.Array  # [A] float32 the action that gave ``top`` (zeros before any)


def feature_vector(features: Features, family: TaskFamily) -> jax.Array:
    parts = [
        jnp.stack([features.t / family.horizon, features.best, features.best_found]),
        features.mask,
    ]
    if family.incumbent:
        parts += [features.top[None], features.incumbent]
    return jnp.concatenate(parts).astype(jnp.float32)


def feature_mask(vector: jax.Array, family: TaskFamily) -> jax.Array:
    """The mask part of feature vectors [..., state_dim]."""
    return vector[..., STATIC_FEATURES : STATIC_FEATURES + family.action_dim]


# Part of the hosted agents' versions: a snapshot of other belief keys must be replayed.
# f2 added ``top`` and ``incumbent`` to t, best, best_found and mask.
BELIEF_FEATURES = "f2"


def feature_arrays(features: Features) -> dict[str, jax.Array]:
    """Features as the entries of a belief dict (the hosted agents' snapshots)."""
    return features._asdict()


def features_of(belief: dict, as_array=jnp.asarray) -> Features:
    """The inverse of ``feature_arrays``; ``as_array=np.asarray`` keeps them on the host."""
    return Features(
        as_array(belief["t"], np.int32),
        *(as_array(belief[name], np.float32) for name in Features._fields[1:]),
    )


def reward_for(features: Features, outcome: jax.Array) -> jax.Array:
    """Reward of one standardised outcome in the features' reward mode."""
    improvement = jnp.maximum(0.0, outcome - features.best)
    return jnp.where(features.best_found > 0, improvement, outcome)


def advance(features: Features, action: jax.Array, outcome: jax.Array) -> Features:
    """The features after ``outcome`` of the frame action ``action``."""
    best = jnp.where(features.best_found > 0, jnp.maximum(features.best, outcome), 0.0)
    higher = (features.t == 0) | (outcome > features.top)
    return features._replace(
        t=features.t + 1,
        best=best,
        top=jnp.where(higher, outcome, features.top),
        incumbent=jnp.where(higher, action, features.incumbent),
    )


@dataclass(frozen=True)
class Group:
    """One simulator of the family and how its tasks sit in the shared frame."""

    prior: str
    size: int  # D (box) or k (arms)
    env: Any
    outcome_mean: float = 0.0
    outcome_std: float = 1.0

    def mask(self, action_dim: int) -> jax.Array:
        return (jnp.arange(action_dim) < self.size).astype(jnp.float32)

    def env_action(self, action: jax.Array) -> jax.Array:
        """Frame action [A] -> simulator action (the first D coords, or the arm index)."""
        if self.prior == "bandit":
            return jnp.argmax(action).astype(jnp.int32)
        return action[: self.size]

    def mean_outcome(self, task: Any, action: jax.Array) -> jax.Array:
        """Noise-free raw outcome of a frame action (for regret)."""
        if self.prior == "bandit":
            return bandit_module.arm_means(task)[self.env_action(action)]
        value = fourier_module.value if self.prior == "fourier" else gp_module.value
        return value(task, self.env_action(action))

    def best_outcome(self, task: Any) -> jax.Array:
        if self.prior == "bandit":
            return bandit_module.best_arm_value(task)
        return self.env.optimum(task)[1]


@dataclass(frozen=True)
class TaskFamily:
    name: str
    action_kind: Literal["box", "categorical"]
    action_dim: int
    horizon: int
    outcome_kind: OutcomeKind
    groups: tuple[Group, ...]
    reward_modes: tuple[RewardMode, ...] = ("cumulative",)
    incumbent: bool = False  # the state shows the best outcome so far and its action

    @property
    def state_dim(self) -> int:
        return STATIC_FEATURES + self.action_dim + (1 + self.action_dim) * self.incumbent

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "action_kind": self.action_kind,
            "action_dim": self.action_dim,
            "horizon": self.horizon,
            "outcome_kind": self.outcome_kind,
            "reward_modes": list(self.reward_modes),
            "incumbent": self.incumbent,
            "groups": [
                {
                    "prior": g.prior,
                    "size": g.size,
                    "outcome_mean": g.outcome_mean,
                    "outcome_std": g.outcome_std,
                }
                for g in self.groups
            ],
        }


# Compiled whole: op by op, the GP prior's task draws took seconds per family built.
@functools.partial(jax.jit, static_argnames=("env", "tasks", "points"))
def _outcome_statistics(env: Any, key: jax.Array, tasks: int = 256, points: int = 64):
    """Mean and std of the outcome of uniform designs over tasks of the prior."""
    task_keys, point_keys = jax.random.split(key)
    batch = jax.vmap(env.sample_task)(jax.random.split(task_keys, tasks))
    dims = env.dims
    x = jax.random.uniform(point_keys, (tasks, points, dims))
    value = fourier_module.value if isinstance(env, simulators.Fourier) else gp_module.value
    y = jax.vmap(lambda task, xs: jax.vmap(value, (None, 0))(task, xs))(batch, x)
    return jnp.mean(y), jnp.std(y)


def continuous_family(
    priors: tuple[str, ...] = ("fourier", "gp"),
    dims: tuple[int, ...] = (1, 2, 3, 4),
    horizon: int = 20,
    reward_modes: tuple[RewardMode, ...] = ("cumulative", "best_found"),
    incumbent: bool = True,
) -> TaskFamily:
    """Box campaigns of 1..D_max parameters, padded to D_max = max(dims)."""
    groups = []
    for prior in priors:
        for d in dims:
            env = simulators.make(prior, dims=d, horizon=horizon)
            mean, std = map(float, _outcome_statistics(env, jax.random.key(d)))
            groups.append(Group(prior, d, env, mean, std))
    return TaskFamily(
        "continuous", "box", max(dims), horizon, "gaussian", tuple(groups), reward_modes, incumbent
    )


def bandit_family(arms: tuple[int, ...] = (2, 3, 4, 5), horizon: int = 50) -> TaskFamily:
    """Beta(1, 1) Bernoulli bandits with k in ``arms``, one-hot over k_max = max(arms)."""
    groups = tuple(
        Group("bandit", k, simulators.make("bandit", arms=k, horizon=horizon)) for k in arms
    )
    return TaskFamily("bandit", "categorical", max(arms), horizon, "bernoulli", groups)


def family_from_json(data: dict) -> TaskFamily:
    """Rebuild a family from a model card (statistics as recorded, not re-estimated)."""
    groups = []
    for g in data["groups"]:
        settings = {"arms": g["size"]} if g["prior"] == "bandit" else {"dims": g["size"]}
        env = simulators.make(g["prior"], horizon=data["horizon"], **settings)
        groups.append(Group(g["prior"], g["size"], env, g["outcome_mean"], g["outcome_std"]))
    return TaskFamily(
        data["name"],
        data["action_kind"],
        data["action_dim"],
        data["horizon"],
        data["outcome_kind"],
        tuple(groups),
        tuple(data["reward_modes"]),
        data.get("incumbent", False),  # cards written before the incumbent features
    )


def initial_features(mask: jax.Array, best_found: jax.Array) -> Features:
    """The features of a fresh task whose active coordinates are ``mask`` [A]."""
    return Features(
        jnp.array(0, jnp.int32),
        jnp.array(0.0, jnp.float32),
        jnp.asarray(best_found, jnp.float32),
        jnp.asarray(mask, jnp.float32),
        jnp.array(0.0, jnp.float32),
        jnp.zeros(jnp.shape(mask), jnp.float32),
    )


def standardise(group: Group, outcome: jax.Array) -> jax.Array:
    return (outcome - group.outcome_mean) / group.outcome_std


def raw_outcome_scale(group: Group) -> np.ndarray:
    return np.array([group.outcome_mean, group.outcome_std])
