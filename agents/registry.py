"""Hosted agent ids -> agent objects. Ids are stable (DESIGN.md); an agent whose
checkpoint is not shipped is simply absent."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

from agents.base import Agent
from agents.baselines.bandits import BayesUCBBandit, ThompsonBandit, UCB1Bandit
from agents.baselines.bayes_optimal import BayesOptimalBanditAgent
from agents.baselines.gp_agents import GPExpectedImprovement, GPThompson, GPUpperConfidenceBound
from agents.baselines.random import RandomAgent
from agents.trained.rl2 import RL2Agent
from agents.trained.varibased import VariBAsEDAgent, VariBAsEDBanditAgent
from agents.trained.varibased import available as checkpoint_shipped

_FACTORIES: dict[str, Callable[[], Agent]] = {
    "random": RandomAgent,
    "gp-ei": GPExpectedImprovement,
    "gp-ucb": GPUpperConfidenceBound,
    "gp-thompson": GPThompson,
    "thompson": ThompsonBandit,
    "bayes-ucb": BayesUCBBandit,
    "ucb1": UCB1Bandit,
    "bayes-optimal-bandit": BayesOptimalBanditAgent,
}
# Trained agents are hosted only when their checkpoint is shipped in agents/checkpoints/.
_FACTORIES.update(
    {a.id: a for a in (VariBAsEDAgent, VariBAsEDBanditAgent) if checkpoint_shipped(a.checkpoint)}
)
if checkpoint_shipped("rl2"):
    _FACTORIES["rl2"] = RL2Agent


def register(agent_id: str, factory: Callable[[], Agent]) -> None:
    _FACTORIES[agent_id] = factory


@cache
def get_agent(agent_id: str) -> Agent:
    if agent_id not in _FACTORIES:
        raise KeyError(f"unknown agent {agent_id!r}; hosted agents: {sorted(_FACTORIES)}")
    return _FACTORIES[agent_id]()


def agent_ids() -> list[str]:
    return sorted(_FACTORIES)
