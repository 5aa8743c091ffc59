"""The exact Bayes-optimal policy for independent Beta(a, b)-Bernoulli bandits.

Dynamic programming over exchangeable count states: the value of a state depends on the
multiset of per-arm (successes, failures) counts only, so a state is stored as the sorted
tuple of its arms' count indices and layer ``t`` holds every such tuple with ``t`` pulls in
total. Each layer is a sorted array of integer keys, so successor look-ups are one vectorised
``searchsorted``. Layer sizes grow like C(t + 2k - 1, 2k - 1) / k!: k = 2 up to T = 50,
k = 3 up to T = 50 and k = 5 up to T = 25 take seconds; k = 5, T = 50 would need ~10^8
states per layer and is refused up front (``MAX_LAYER_STATES``, ``tractable``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np

from agents.base import Belief
from agents.baselines.bandits import BanditAgent
from agents.space import DesignSpace

MAX_LAYER_STATES = 2_000_000


def tractable(arms: int, horizon: int) -> bool:
    """Whether the last decision layer stays under ``MAX_LAYER_STATES`` (the ordered count
    states over k!, a close estimate of the exchangeable ones)."""
    last = max(horizon - 1, 0)
    return math.comb(last + 2 * arms - 1, 2 * arms - 1) / math.factorial(arms) <= MAX_LAYER_STATES


@dataclass(frozen=True)
class ValueTables:
    """Per layer t = 0..T: sorted state keys [S_t] and optimal values-to-go [S_t]."""

    arms: int
    horizon: int
    prior: tuple[float, float]
    keys: tuple[np.ndarray, ...]
    values: tuple[np.ndarray, ...]

    @property
    def radix(self) -> int:
        return arm_index(0, self.horizon + 1)


def arm_index(successes: np.ndarray | int, pulls: np.ndarray | int) -> np.ndarray | int:
    """Index of one arm's (successes, pulls) state in the triangle of count states."""
    return pulls * (pulls + 1) // 2 + successes


def _encode(states: np.ndarray, radix: int) -> np.ndarray:
    """Arm-index rows [S, k] -> one integer key per exchangeable state (rows sorted first)."""
    ordered = np.sort(states, axis=1)
    powers = radix ** np.arange(states.shape[1] - 1, -1, -1, dtype=np.int64)
    return ordered.astype(np.int64) @ powers


def _decode(keys: np.ndarray, arms: int, radix: int) -> np.ndarray:
    digits = [(keys // radix**p) % radix for p in range(arms - 1, -1, -1)]
    return np.stack(digits, axis=1)


def _pulls_and_successes(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pulls = np.floor((np.sqrt(8 * index + 1) - 1) / 2).astype(np.int64)
    return pulls, index - pulls * (pulls + 1) // 2


def _successors(states: np.ndarray, arm: int, radix: int) -> tuple[np.ndarray, np.ndarray]:
    """Keys after pulling ``arm`` of every state [S, k]: (on a success, on a failure)."""
    pulls, successes = _pulls_and_successes(states[:, arm])
    win, loss = states.copy(), states.copy()
    win[:, arm] = arm_index(successes + 1, pulls + 1)
    loss[:, arm] = arm_index(successes, pulls + 1)
    return _encode(win, radix), _encode(loss, radix)


def _success_probability(states: np.ndarray, arm: int, prior: tuple[float, float]) -> np.ndarray:
    pulls, successes = _pulls_and_successes(states[:, arm])
    return (prior[0] + successes) / (prior[0] + prior[1] + pulls)


def _action_values(
    states: np.ndarray,
    next_keys: np.ndarray,
    next_values: np.ndarray,
    prior: tuple[float, float],
    radix: int,
) -> np.ndarray:
    """Q(state, arm) [S, k] of arm-index rows [S, k] given the next layer's values."""
    q = np.empty(states.shape, dtype=np.float64)
    for arm in range(states.shape[1]):
        win, loss = _successors(states, arm, radix)
        p = _success_probability(states, arm, prior)
        v_win = next_values[np.searchsorted(next_keys, win)]
        v_loss = next_values[np.searchsorted(next_keys, loss)]
        q[:, arm] = p * (1.0 + v_win) + (1.0 - p) * v_loss
    return q


@cache
def value_tables(arms: int, horizon: int, a: float = 1.0, b: float = 1.0) -> ValueTables:
    """Forward pass enumerates the layered lattice, backward pass fills in the values."""
    if not tractable(arms, horizon):
        raise ValueError(f"the exact DP for k={arms}, T={horizon} is too large")
    radix = arm_index(0, horizon + 1)
    keys = [np.zeros(1, dtype=np.int64)]
    for _ in range(horizon):
        states = _decode(keys[-1], arms, radix)
        nxt = np.concatenate([np.concatenate(_successors(states, i, radix)) for i in range(arms)])
        keys.append(np.unique(nxt))
    values = [np.zeros(len(keys[-1]))]
    for t in range(horizon - 1, -1, -1):
        states = _decode(keys[t], arms, radix)
        values.insert(0, _action_values(states, keys[t + 1], values[0], (a, b), radix).max(1))
    return ValueTables(arms, horizon, (a, b), tuple(keys), tuple(values))


def bayes_optimal_value(k: int, horizon: int, a: float = 1.0, b: float = 1.0) -> float:
    """Expected total reward of the Bayes-optimal policy over ``horizon`` pulls."""
    return float(value_tables(k, horizon, float(a), float(b)).values[0][0])


class BayesOptimalBanditAgent(BanditAgent):
    """Acts on the exact DP tables; the horizon comes from the constructor and is stored in
    the belief (``belief["horizon"]``, which the harness may overwrite after init_belief)."""

    id = "bayes-optimal-bandit"
    description = "exact Bayes-optimal Beta-Bernoulli bandit policy by dynamic programming"

    def __init__(self, horizon: int = 20, a: float = 1.0, b: float = 1.0):
        super().__init__(a, b)
        self.horizon = horizon

    def unsupported_reason(self, space: DesignSpace) -> str | None:
        reason = super().unsupported_reason(space)
        if reason is None and not tractable(space.frame_dim, self.horizon):
            return (
                f"the exact DP for {space.frame_dim} arms and horizon {self.horizon} is too large"
            )
        return reason

    def init_belief(self, space: DesignSpace, seed: int) -> Belief:
        belief = super().init_belief(space, seed)
        belief["horizon"] = np.array(self.horizon)
        return belief

    def fantasise(self, successes: np.ndarray, failures: np.ndarray, arm: int) -> None:
        """The DP plans on integer counts: pending pulls are not fantasised, so a batch
        repeats the optimal arm of the observed state."""

    def arm_scores(
        self,
        successes: np.ndarray,
        failures: np.ndarray,
        belief: Belief,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Q-values of the current state; past the horizon, the posterior mean (greedy)."""
        horizon = int(belief["horizon"])
        pulls = successes + failures
        t = int(round(pulls.sum()))
        integral = np.allclose(successes, np.round(successes))
        if t >= horizon or not integral:
            return (self.a + successes) / (self.a + self.b + pulls)
        tables = value_tables(len(successes), horizon, self.a, self.b)
        state = arm_index(np.round(successes).astype(np.int64), np.round(pulls).astype(np.int64))
        return _action_values(
            state[None], tables.keys[t + 1], tables.values[t + 1], tables.prior, tables.radix
        )[0]
