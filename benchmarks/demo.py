"""A short simulated campaign: the ``random`` agent on one ``fourier`` task, via the Agent
interface, with the simple regret after every experiment (``basil demo``, ``make run``)."""

from __future__ import annotations

import jax
import numpy as np
from rich.console import Console
from rich.table import Table

from agents.base import PlanningBudget
from agents.registry import get_agent
from agents.space import DesignSpace
from simulators.fourier import Fourier


def run_demo(steps: int, dims: int, seed: int) -> None:
    """Run ``steps`` experiments on a ``dims``-dimensional fourier task; print a table."""
    prior = Fourier(dims=dims, horizon=steps)
    task_key, env_key, agent_key = jax.random.split(jax.random.key(seed), 3)
    task = prior.sample_task(task_key)
    _, r_star = jax.jit(prior.optimum)(task)
    step = jax.jit(prior.step)
    # The task's domain [0, 1]^D is exactly the agent frame of this space.
    space = DesignSpace.build(
        [{"name": f"x{i + 1}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(dims)]
    )
    agent = get_agent("random")
    belief = agent.init_belief(space, seed)
    state, _ = prior.reset(env_key, task)
    table = Table(title=f"random search on a {dims}-D fourier task (seed {seed})")
    for column in ("step", "x", "y", "best so far", "simple regret"):
        table.add_column(column, justify="right")
    best = -np.inf
    for t in range(1, steps + 1):
        no_pending = np.zeros((0, space.frame_dim))
        proposal = agent.propose(
            space, belief, no_pending, 1, PlanningBudget(), jax.random.fold_in(agent_key, t)
        )
        x = proposal.points[0]
        state, timestep = step(jax.random.fold_in(env_key, t), state, x.astype(np.float32), task)
        y = float(timestep.observation[0])
        belief = agent.update(space, belief, x, y)
        best = max(best, y)
        point = "(" + ", ".join(f"{v:.3f}" for v in x) + ")"
        regret = float(r_star) - best
        table.add_row(str(t), point, f"{y:.4f}", f"{best:.4f}", f"{regret:.4f}")
    console = Console()
    console.print(table)
    console.print(f"optimum r* = {float(r_star):.6f}")
