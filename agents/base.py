"""The interface every hosted agent offers the service and the benchmark harness.

An agent is stateless: the per-campaign belief is a flat dict of numpy arrays (so the
service can serialise it into a snapshot and rebuild it by replaying the observation log).
All points are in the agent frame of ``agents.space`` (unit cube, outcomes maximised).
"""

from __future__ import annotations

import io
import json
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from agents.space import DesignSpace

Belief = dict[str, np.ndarray]


@dataclass(frozen=True)
class PlanningBudget:
    """Per-request planner budget; ``None`` keeps the agent's default."""

    particles: int | None = None
    depth: int | None = None


@dataclass(frozen=True)
class Proposal:
    points: np.ndarray  # [count, frame_dim], valid (projected) frame points
    candidate_index: np.ndarray | None = None  # [count] pool indices, pool campaigns only


@dataclass(frozen=True)
class BeliefSummary:
    step: int  # observations absorbed so far
    entropy: float  # differential entropy of the belief (nats)
    consecutive_kl: float  # KL(b_t || b_{t-1}); 0 before the first observation
    ood_score: float  # larger = the campaign looks less like what the agent knows
    mean: np.ndarray  # predictive mean at the query points [Q], agent frame
    std: np.ndarray  # predictive std at the query points [Q]


class ProposalRequest(NamedTuple):
    """The arguments of one ``Agent.propose`` call, for merged execution."""

    space: DesignSpace
    belief: Belief
    pending: np.ndarray
    count: int
    budget: PlanningBudget
    key: jax.Array
    excluded: np.ndarray | None = None


class Agent(ABC):
    """Stable id, a version that changes when its checkpoint changes, and five methods."""

    id: ClassVar[str]
    version: ClassVar[str] = "1"
    description: ClassVar[str] = ""
    design_spaces: ClassVar[str] = "any"  # shown by GET /v1/agents

    def unsupported_reason(self, space: DesignSpace) -> str | None:
        """``None`` if the agent can run campaigns on ``space``, else why not."""
        return None

    @abstractmethod
    def init_belief(self, space: DesignSpace, seed: int) -> Belief: ...

    @abstractmethod
    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        """Absorb one observation: frame point ``x`` [frame_dim], frame outcome ``y``."""

    @abstractmethod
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
        """``count`` distinct experiments, planned as if ``pending`` [P, frame_dim] were
        already running (their outcomes fantasised). ``excluded`` [N] bool marks pool
        members that are measured or pending and must not be proposed."""

    def propose_many(self, requests: list[ProposalRequest]) -> list[Proposal]:
        """Several campaigns' proposals at once. Agents whose planner vmaps over roots
        override this so the executor can merge concurrent requests into one call."""
        return [self.propose(*request) for request in requests]

    @abstractmethod
    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        """Diagnostics of the belief and the predictive at ``query`` [Q, frame_dim]."""


def configure_belief(belief: Belief, horizon: int, reward: str) -> tuple[Belief, bool]:
    """Tell an agent the campaign length and reward mode through the belief keys it
    declares (``horizon``, ``reward``) right after ``init_belief``; returns whether the
    agent takes the reward mode. The service and the benchmark harness both start
    campaigns this way."""
    belief = dict(belief)
    if "horizon" in belief:
        belief["horizon"] = np.array(horizon)
    takes_reward = "reward" in belief
    if takes_reward:
        belief["reward"] = np.array(reward)
    return belief, takes_reward


def padded_actions(points: np.ndarray, width: int) -> np.ndarray:
    """Frame points [..., D] as a trained network's actions [..., width]: zeros pad the
    coordinates a D-parameter campaign does not have (its mask tells the network)."""
    points = np.asarray(points, np.float32)
    padded = np.zeros((*points.shape[:-1], width), np.float32)
    padded[..., : points.shape[-1]] = points
    return padded


def free_candidates(space: DesignSpace, count: int, excluded: np.ndarray | None) -> np.ndarray:
    """The pool members [N] bool that may be proposed, or a ValueError (before anything is
    planned) when fewer than ``count`` are left."""
    free = np.ones(len(space.pool), bool)
    if excluded is not None:
        free &= ~np.asarray(excluded, bool)
    if free.sum() < count:
        raise ValueError(f"only {int(free.sum())} unused candidates left, {count} requested")
    return free


def greedy_pool_proposal(
    space: DesignSpace,
    state: Any,
    count: int,
    key: jax.Array,
    excluded: np.ndarray | None,
    vectors: np.ndarray,
    choose: Callable[[Any, np.ndarray, jax.Array], int],
    fantasise: Callable[[Any, jax.Array, jax.Array], Any],
) -> Proposal:
    """``count`` distinct pool members, each chosen by ``choose(state, free, key)`` and then
    fantasised into ``state`` by ``fantasise(state, vectors[index], key)`` before the next
    pick (``vectors`` [N, A]: the pool in the agent's action frame)."""
    free = free_candidates(space, count, excluded)
    chosen = []
    for k in jax.random.split(key, count):
        choose_key, fantasy_key = jax.random.split(k)
        index = int(choose(state, free, choose_key))
        chosen.append(index)
        free = free.copy()
        free[index] = False
        state = fantasise(state, jnp.asarray(vectors[index]), fantasy_key)
    index = np.asarray(chosen)
    return Proposal(space.pool[index], index)


def padded_to_power_of_two(items: list) -> list:
    """Padded by repeating the last, so that merged calls compile for a few sizes only."""
    return items + items[-1:] * ((1 << (len(items) - 1).bit_length()) - len(items))


def requested_reward_mode(belief: Belief, trained_modes: tuple[str, ...]) -> str | None:
    """The mode to re-initialise a trained agent's belief in, when ``configure_belief`` set a
    ``reward`` key that the belief's ``best_found`` flag does not match yet; ``None`` once the
    campaign has observations (the mode is fixed from then on) or when nothing changed."""
    if int(belief["t"]) != 0:
        return None
    wanted = str(belief.get("reward", "")) == "best_found" and "best_found" in trained_modes
    if wanted == bool(belief["best_found"]):
        return None
    return "best_found" if wanted else "cumulative"


_BELIEF_MAGIC = b"basil-belief-1\n"


def dumps_belief(belief: Belief) -> bytes:
    """Serialise a belief for a snapshot: a magic line, a JSON header naming every array's
    dtype and shape, then the arrays' bytes (no pickle). Reading it back costs a tenth of
    what npz did (the ``ast`` parse of one npz header per array dominated a proposal)."""
    arrays = {name: np.asarray(value) for name, value in belief.items()}
    for name, array in arrays.items():
        if array.dtype.hasobject:
            raise ValueError(f"belief entry {name!r} holds Python objects; use numeric arrays")
    header = json.dumps([[k, a.dtype.str, a.shape] for k, a in arrays.items()]).encode()
    parts = [_BELIEF_MAGIC, len(header).to_bytes(4, "little"), header]
    return b"".join(parts + [a.tobytes() for a in arrays.values()])


def loads_belief(blob: bytes) -> Belief:
    blob = bytes(blob)  # a driver may hand back a memoryview
    if blob.startswith(b"PK"):  # npz, as snapshots were written before the header format
        with np.load(io.BytesIO(blob), allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    if not blob.startswith(_BELIEF_MAGIC):
        raise ValueError("not a serialised belief")
    start = len(_BELIEF_MAGIC) + 4
    offset = start + int.from_bytes(blob[len(_BELIEF_MAGIC) : start], "little")
    belief = {}
    for name, dtype, shape in json.loads(blob[start:offset]):
        dtype, count = np.dtype(dtype), math.prod(shape)
        array = np.reshape(np.frombuffer(blob, dtype, count, offset), shape)
        belief[name] = array.copy()  # writable, like the arrays it was made from
        offset += dtype.itemsize * count
    return belief
