"""A campaign's outcomes in the trained network's units, whatever units the lab reports in.

The networks were trained on outcomes standardised with their prior's statistics, but a
campaign's outcomes come in its own units (a yield in percent, a time in seconds): fed
through the prior's statistics, a campaign reported ``30 y + 40`` left varibased no better
than random (validation fourier D=2: cumulative regret 21.0 against 11.4), while the GP
agents, which standardise on their data, were unchanged. So a hosted agent whose model card
has an ``outcome_reference`` (the shipped ``varibased``; see ``agents.trained.rl2`` for why
the shipped ``rl2`` has none) standardises on the campaign's data too, with an affine map
``z = (y - shift) / scale`` that is the same for every affine change of units (``a y + b``,
``a > 0``):

- after ``n >= 2`` outcomes with mean ``m`` and spread ``s``, the outcomes are given the
  mean and spread that the agent's own first ``n`` outcomes had on in-prior campaigns (the
  model card's ``outcome_reference``; an agent's outcomes are no sample of the prior under
  uniform designs, it seeks the high ones): ``scale = s / ref_std[n]``, ``shift = m -
  scale ref_mean[n]``;
- one outcome fixes the shift only, and none fixes nothing: the prior's statistics fill in.

A new outcome moves the map of the earlier ones, so the belief is recomputed from the
campaign's whole history in one compiled call, padded to a power of two.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# Frame actions [n, A] (float32) and raw frame outcomes [n] (float64: a lab may report
# values far from zero, 1e6 + y, whose variation float32 would round away).
HISTORY_KEYS = ("history_x", "history_y")
SHORTEST_REPLAY = 8  # replays compile for 8, 16, 32, ... observations


def reference_statistics(outcomes: np.ndarray) -> dict[str, list[float]]:
    """Mean over campaigns [C, T] of the running mean and running spread (ddof 1) of the
    first ``n`` standardised outcomes, for n = 1..T (the spread of one outcome is 1)."""
    outcomes = np.asarray(outcomes, float)
    steps = outcomes.shape[1]
    mean = [outcomes[:, :n].mean(axis=1).mean() for n in range(1, steps + 1)]
    std = [1.0] + [outcomes[:, :n].std(axis=1, ddof=1).mean() for n in range(2, steps + 1)]
    return {"mean": [round(float(v), 5) for v in mean], "std": [round(float(v), 5) for v in std]}


def reference_table(outcomes: np.ndarray, cells: list[tuple[str, int, str]]) -> list[dict]:
    """``reference_statistics`` of campaigns [C, T] per (prior, size, reward mode) of
    ``cells`` (one per campaign), as a model card's ``outcome_reference`` groups."""
    outcomes = np.asarray(outcomes)
    table = []
    for cell in dict.fromkeys(cells):
        rows = outcomes[[c == cell for c in cells]]
        table.append(dict(zip(("prior", "size", "mode"), cell, strict=True)))
        table[-1] |= reference_statistics(rows) | {"campaigns": len(rows)}
    return table


def campaign_frame(
    outcomes: Any,
    reference: dict[str, Any],
    prior_mean: float,
    prior_std: float,
    real: Any = None,
    xp: Any = np,
) -> tuple[Any, Any]:
    """``(shift, scale)`` that map the campaign's raw frame outcomes into network units.

    ``real`` masks the observed entries of a fixed-shape ``outcomes`` (all, when None), and
    ``xp=jnp`` traces the same rule (training under the hosted frame); hosting calls it with
    NumPy in float64 and gets floats back."""
    real = xp.ones(outcomes.shape, bool) if real is None else real
    n = xp.sum(real)
    mean = xp.sum(xp.where(real, outcomes, 0.0)) / xp.maximum(n, 1)
    squares = xp.sum(xp.where(real, (outcomes - mean) ** 2, 0.0))
    spread = xp.sqrt(squares / xp.maximum(n - 1, 1))  # zero for fewer than two outcomes
    at = xp.clip(n, 1, len(reference["mean"])) - 1
    ref_mean, ref_std = (xp.asarray(reference[k])[at] for k in ("mean", "std"))
    scale = xp.where(spread > 0, spread / ref_std, prior_std)
    shift = xp.where(n == 0, prior_mean, mean - scale * ref_mean)
    if xp is np:
        return float(shift), float(scale)
    return shift, scale


def with_observation(belief: dict, action: np.ndarray, outcome: float) -> dict[str, np.ndarray]:
    """The history keys with one more observation (raw frame outcome) appended."""
    actions = np.asarray(belief[HISTORY_KEYS[0]], np.float32)
    actions = np.concatenate([actions, np.asarray(action, np.float32)[None]])
    outcomes = np.append(np.asarray(belief[HISTORY_KEYS[1]], np.float64), float(outcome))
    return dict(zip(HISTORY_KEYS, (actions, outcomes), strict=True))


def empty_history(action_dim: int) -> dict[str, np.ndarray]:
    empty = (np.zeros((0, action_dim), np.float32), np.zeros((0,), np.float64))
    return dict(zip(HISTORY_KEYS, empty, strict=True))


def padded_history(actions: np.ndarray, outcomes: np.ndarray) -> tuple[np.ndarray, ...]:
    """History (network outcomes) left-padded with zeros to a power of two (at least
    ``SHORTEST_REPLAY``), in float32."""
    n = len(outcomes)
    length = max(SHORTEST_REPLAY, 1 << max(n - 1, 0).bit_length())
    padded_actions = np.zeros((length, actions.shape[1]), np.float32)
    padded_actions[length - n :] = actions
    padded_outcomes = np.zeros((length,), np.float32)
    padded_outcomes[length - n :] = outcomes
    return padded_actions, padded_outcomes, np.int32(n)


def stepwise(step: Callable[[Any, jax.Array, jax.Array], Any]) -> Callable:
    """A replay that folds ``step(state, action, outcome)`` over the last ``count`` of the
    left-padded observations, one after another (traceable)."""

    def replay(state, actions: jax.Array, outcomes: jax.Array, count: jax.Array):
        def body(state, observation):
            real, action, outcome = observation
            new = step(state, action, outcome)
            return jax.tree.map(lambda n, o: jnp.where(real, n, o), new, state), None

        real = jnp.arange(outcomes.shape[0]) >= outcomes.shape[0] - count
        return jax.lax.scan(body, state, (real, actions, outcomes))[0]

    return replay


class CampaignScaling:
    """A hosted agent's outcome frame: on the campaign's data where its model card has an
    ``outcome_reference``, else in the prior's units (``enabled`` is False).

    ``replay(start, actions, outcomes, count)`` gives the agent's arrays after the last
    ``count`` of the left-padded observations from ``start`` (traceable; ``stepwise`` makes
    one of an update step), and ``start(space, mode)`` the arrays a campaign starts from."""

    def __init__(self, card: dict, replay: Callable, start: Callable[[Any, str], dict]):
        groups = card.get("outcome_reference", {}).get("groups", [])
        self.table = {(r["prior"], r["size"], r["mode"]): r for r in groups}
        self.enabled = bool(self.table)
        self._replay = jax.jit(replay)
        self._start = start
        self._starts: dict[tuple[int, str], dict] = {}

    @property
    def version_tag(self) -> str:
        """Part of the agent's version: a belief with a history is another layout."""
        return "+data-scaled-f64" if self.enabled else ""

    def empty_history(self, action_dim: int) -> dict[str, np.ndarray]:
        return empty_history(action_dim) if self.enabled else {}

    def frame(self, group: Any, belief: dict) -> tuple[float, float]:
        """``(shift, scale)`` of a campaign belief of training group ``group`` (its prior,
        size and outcome statistics): a raw frame outcome ``y`` is ``(y - shift) / scale``
        to the network."""
        if not self.enabled:
            return group.outcome_mean, group.outcome_std
        reference = self.table[(group.prior, group.size, str(belief["reward"]))]
        return campaign_frame(
            belief[HISTORY_KEYS[1]], reference, group.outcome_mean, group.outcome_std
        )

    def replayed(
        self, space: Any, group: Any, belief: dict, mode: str, action: np.ndarray, y: float
    ) -> tuple[dict, dict[str, np.ndarray]]:
        """The agent's arrays after the campaign's history and one more observation,
        replayed from the start in the new frame; and the new history."""
        history = with_observation(belief, action, y)
        shift, scale = self.frame(group, {**belief, **history, "reward": mode})
        # Scaled in float64 before the cast, so a large offset in the lab's units cancels.
        outcomes = (history[HISTORY_KEYS[1]] - shift) / scale
        actions, outcomes, count = padded_history(history[HISTORY_KEYS[0]], outcomes)
        key = (space.frame_dim, mode)
        if key not in self._starts:
            self._starts[key] = self._start(space, mode)
        new = self._replay(self._starts[key], actions, outcomes, count)
        return jax.device_get(new), history
