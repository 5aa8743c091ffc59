"""Bandit policies for one categorical parameter (k arms) with a binary outcome.

The belief is the Beta(a + successes, b + failures) posterior of every arm: per-arm count
arrays, plus the last pull (for the consecutive KL and the OOD score). Frame outcomes must be
0 or 1. Pending pulls and earlier members of a batch are fantasised Kriging-believer style: the
arm gets its posterior mean as a fractional success and the rest as a fractional failure.
"""

from __future__ import annotations

from abc import abstractmethod

import jax
import numpy as np
from scipy import special, stats

from agents.base import Agent, Belief, BeliefSummary, PlanningBudget, Proposal
from agents.space import DesignSpace


def _beta_kl(a1: float, b1: float, a2: float, b2: float) -> float:
    """KL(Beta(a1, b1) || Beta(a2, b2))."""
    return float(
        special.betaln(a2, b2)
        - special.betaln(a1, b1)
        + (a1 - a2) * special.digamma(a1)
        + (b1 - b2) * special.digamma(b1)
        + (a2 - a1 + b2 - b1) * special.digamma(a1 + b1)
    )


class BanditAgent(Agent):
    """Shared belief and batching; a policy only scores the arms (``arm_scores``)."""

    design_spaces = "one categorical parameter, binary outcome"

    def __init__(self, a: float = 1.0, b: float = 1.0):
        self.a, self.b = float(a), float(b)

    def unsupported_reason(self, space: DesignSpace) -> str | None:
        if len(space.parameters) != 1 or space.parameters[0].type != "categorical":
            return f"{self.id} needs exactly one categorical parameter (the arms)"
        if space.is_pool:
            return f"{self.id} pulls arms repeatedly; a candidate pool forbids re-measuring"
        return None

    def init_belief(self, space: DesignSpace, seed: int) -> Belief:
        arms = space.frame_dim
        return {
            "successes": np.zeros(arms),
            "failures": np.zeros(arms),
            "last_arm": np.array(-1),
            "last_outcome": np.array(0.0),
        }

    def update(self, space: DesignSpace, belief: Belief, x: np.ndarray, y: float) -> Belief:
        if y not in (0.0, 1.0):
            raise ValueError(f"{self.id} needs binary outcomes (0 or 1 in the frame), got {y}")
        arm = int(np.argmax(x))
        out = {k: np.array(v, copy=True) for k, v in belief.items()}
        out["successes"][arm] += y
        out["failures"][arm] += 1.0 - y
        out["last_arm"], out["last_outcome"] = np.array(arm), np.array(float(y))
        return out

    @abstractmethod
    def arm_scores(
        self,
        successes: np.ndarray,
        failures: np.ndarray,
        belief: Belief,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Score per arm [k]; the proposal pulls an arg-max (ties broken at random)."""

    def fantasise(self, successes: np.ndarray, failures: np.ndarray, arm: int) -> None:
        """Kriging believer: absorb a pending pull of ``arm`` at its posterior mean."""
        p = (self.a + successes[arm]) / (self.a + self.b + successes[arm] + failures[arm])
        successes[arm] += p
        failures[arm] += 1.0 - p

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
        successes = np.array(belief["successes"], dtype=float)
        failures = np.array(belief["failures"], dtype=float)
        for x in np.asarray(pending).reshape(-1, space.frame_dim):
            self.fantasise(successes, failures, int(np.argmax(x)))
        # numpy randomness seeded by the key: deterministic, and no device dispatch per pull
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())
        arms = []
        for _ in range(count):
            scores = self.arm_scores(successes, failures, belief, rng)
            best = np.flatnonzero(scores >= scores.max() - 1e-12)
            arm = int(rng.choice(best))
            self.fantasise(successes, failures, arm)
            arms.append(arm)
        return Proposal(np.eye(space.frame_dim)[arms])

    def summarize(self, space: DesignSpace, belief: Belief, query: np.ndarray) -> BeliefSummary:
        """Entropy: sum of the arms' Beta entropies. KL and OOD look at the last pull only:
        KL of that arm's posterior to its previous one, and -log p(last outcome | before)."""
        alpha = self.a + belief["successes"]
        beta = self.b + belief["failures"]
        entropy = float(np.sum(stats.beta.entropy(alpha, beta)))
        kl = ood = 0.0
        arm = int(belief["last_arm"])
        if arm >= 0:
            y = float(belief["last_outcome"])
            a0, b0 = alpha[arm] - y, beta[arm] - (1.0 - y)
            kl = _beta_kl(alpha[arm], beta[arm], a0, b0)
            p_before = a0 / (a0 + b0)
            ood = -float(np.log(p_before if y == 1.0 else 1.0 - p_before))
        chosen = np.argmax(np.asarray(query).reshape(-1, space.frame_dim), axis=1)
        mean = stats.beta.mean(alpha, beta)[chosen]
        std = stats.beta.std(alpha, beta)[chosen]
        step = int(round(float(np.sum(belief["successes"] + belief["failures"]))))
        return BeliefSummary(step, entropy, kl, ood, mean, std)


class ThompsonBandit(BanditAgent):
    id = "thompson"
    description = "Beta-Bernoulli Thompson sampling"

    def arm_scores(self, successes, failures, belief, rng):
        return rng.beta(self.a + successes, self.b + failures)


class BayesUCBBandit(BanditAgent):
    """Upper quantile 1 - 1 / (t (log T)^c) of each arm's posterior, t = pulls so far + 1
    (Kaufmann, Cappé and Garivier 2012). With the default c = 0 the horizon T is unused."""

    id = "bayes-ucb"
    description = "Bayes-UCB: upper posterior quantile of every arm"

    def __init__(self, a: float = 1.0, b: float = 1.0, c: float = 0.0, horizon: int = 20):
        super().__init__(a, b)
        self.c, self.horizon = c, horizon

    def arm_scores(self, successes, failures, belief, rng):
        t = float(np.sum(successes + failures)) + 1.0
        level = 1.0 - 1.0 / (t * np.log(max(self.horizon, 2)) ** self.c)
        return stats.beta.ppf(level, self.a + successes, self.b + failures)


class UCB1Bandit(BanditAgent):
    """Empirical mean + sqrt(2 ln t / n_i) (Auer et al. 2002); unpulled arms come first."""

    id = "ucb1"
    description = "UCB1: empirical mean plus a confidence radius"

    def arm_scores(self, successes, failures, belief, rng):
        pulls = successes + failures
        t = max(float(np.sum(pulls)), 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            scores = successes / pulls + np.sqrt(2.0 * np.log(t) / pulls)
        return np.where(pulls > 0, scores, np.inf)
