"""What merging buys in the planner alone: ``C`` campaigns' proposals one ``propose`` at a
time against one ``propose_many`` call, in process (no HTTP, no database), same requests.

    python -m benchmarks.merged_planning [--agents gp-ei,varibased] [--campaigns 32]
        [--repeats 5] [--particles N] [--json PATH]

Every campaign is a 2-D box with ``--observations`` results of a smooth function; both
paths are compiled before timing. Medians over ``--repeats``; the ratio (lone / merged)
is what the service's executor can gain at most from merging at that concurrency.
``--particles`` sets the planning budget of every request (default: each agent's own).
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path
from typing import Annotated

import jax
import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from agents import registry
from agents.base import PlanningBudget, ProposalRequest
from agents.space import DesignSpace


def requests_for(
    agent, campaigns: int, observations: int, budget: PlanningBudget
) -> list[ProposalRequest]:
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)]
    )
    rng = np.random.default_rng(0)
    requests = []
    for c in range(campaigns):
        belief = agent.init_belief(space, c)
        for x in rng.uniform(size=(observations, 2)):
            belief = agent.update(space, belief, x, float(-np.sum((x - 0.3) ** 2)))
        pending = np.zeros((0, 2))
        requests.append(ProposalRequest(space, belief, pending, 1, budget, jax.random.key(c)))
    return requests


def _seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(
    agent_id: str, campaigns: int, observations: int, repeats: int, particles: int | None = None
) -> dict:
    agent = registry.get_agent(agent_id)
    requests = requests_for(agent, campaigns, observations, PlanningBudget(particles=particles))
    lone = lambda: [agent.propose(*r) for r in requests]
    merged = lambda: agent.propose_many(requests)
    lone(), merged()  # compile both paths
    lone_s = [_seconds(lone) for _ in range(repeats)]
    merged_s = [_seconds(merged) for _ in range(repeats)]
    return {
        "agent": agent_id,
        "campaigns": campaigns,
        "observations": observations,
        "particles": particles,
        "repeats": repeats,
        "lone_ms": 1e3 * statistics.median(lone_s),
        "merged_ms": 1e3 * statistics.median(merged_s),
        "ratio": statistics.median(lone_s) / statistics.median(merged_s),
    }


def main(
    agents: Annotated[str, typer.Option(help="comma-separated agent ids")] = "gp-ei,varibased",
    campaigns: Annotated[int, typer.Option(help="concurrent campaigns")] = 32,
    observations: Annotated[int, typer.Option(help="results per campaign")] = 10,
    repeats: Annotated[int, typer.Option(help="timed repeats (median)")] = 5,
    particles: Annotated[int | None, typer.Option(help="planning budget")] = None,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """Lone proposals against one merged call, per agent; table and JSON."""
    console = Console()
    rows = []
    for agent_id in agents.split(","):
        rows.append(measure(agent_id, campaigns, observations, repeats, particles))
        console.log(rows[-1])
    budget = f", {particles} particles" if particles else ""
    table = Table(title=f"{campaigns} proposals{budget}, in process, median of {repeats}")
    for column in ("agent", "one by one ms", "merged ms", "ratio"):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(r["agent"], f"{r['lone_ms']:.1f}", f"{r['merged_ms']:.1f}",
                      f"{r['ratio']:.2f}")  # fmt: skip
    console.print(table)
    if json_path is not None:
        report = {"results": rows, "cpus": os.cpu_count(), "load_average": os.getloadavg()}
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    typer.run(main)
