"""How well does each agent's belief know the function, given the same data?

Every agent absorbs the same experiments: ``STEPS`` uniform random designs per held-out task
and their measured outcomes. After each one, its belief's predictive (``Agent.summarize``)
is scored against the true noise-free values on the exploration diagnostic's grid:

- ``rmse``: root mean squared error of the predictive mean over the grid;
- ``coverage`` and ``belief_nll``: as in ``benchmarks.exploration`` (share of the truth
  inside the central 95% interval; mean negative log predictive density).

Uniform designs take each agent's own search out of the comparison, so a gap here is a gap
in the belief: how much of the function its summary of the data holds. Means with 99% BCa
intervals per step; JSON and one PNG (RMSE on top, coverage below, one column per cell).

    python -m benchmarks.belief_fit [--tasks 128] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import jax
import numpy as np
import typer
from rich.table import Table

from agents.base import configure_belief
from benchmarks import stats
from benchmarks.agents import SEED
from benchmarks.exploration import (
    calibration,
    coverage_axis,
    grid_values,
    means_at,
    query_grid,
    run_cells,
)
from benchmarks.harness import DEFAULT_TASKS, Suite, build_suite, campaign_seed, resolve_agent
from benchmarks.plots import plt, save_figure

AGENTS = ["varibased", "rl2", "gp-ucb"]  # gp-ucb's belief is the GP posterior GP-EI uses too
STEPS = 20
MEASURES = ("rmse", "coverage", "belief_nll")


def random_designs(suite: Suite, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Uniform designs [N, T, D] in the unit-cube frame and their measured outcomes [N, T]."""
    dims = suite.spaces[0].frame_dim
    designs = np.random.default_rng(seed).uniform(size=(suite.size, steps, dims))
    root = jax.random.fold_in(jax.random.key(seed), 3)
    no_index = np.zeros(suite.size, int)
    outcomes = np.stack(
        [
            suite.outcomes(jax.random.fold_in(root, t), suite.actions(designs[:, t], no_index))
            for t in range(steps)
        ],
        axis=1,
    )
    return designs, outcomes


def trace_beliefs(
    agent_id: str,
    suite: Suite,
    designs: np.ndarray,
    outcomes: np.ndarray,
    grid: np.ndarray,
    seed: int,
) -> dict[str, np.ndarray]:
    """The agent's predictive on the grid after each observation: mean and std [N, T, G]."""
    agent = resolve_agent(agent_id)
    tasks, steps = outcomes.shape
    mean, std = np.zeros((tasks, steps, len(grid))), np.zeros((tasks, steps, len(grid)))
    for i, space in enumerate(suite.spaces):
        # The reward mode only matters to agents that plan; every agent sees it the same way.
        belief, _ = configure_belief(
            agent.init_belief(space, campaign_seed(seed, i)), steps, "cumulative"
        )
        for t in range(steps):
            belief = agent.update(space, belief, designs[i, t], float(outcomes[i, t]))
            summary = agent.summarize(space, belief, grid)
            mean[i, t], std[i, t] = summary.mean, summary.std
    return {"mean": mean, "std": std}


def cell_rows(
    prior: str, dims: int, tasks: int, seed: int, steps: int = STEPS, agents=AGENTS
) -> list[dict[str, Any]]:
    suite = build_suite(prior, dims=dims, arms=2, steps=steps, tasks=tasks, seed=seed)
    grid = query_grid(dims)
    truth = grid_values(suite, grid)
    designs, outcomes = random_designs(suite, steps, seed)
    rows = []
    for agent_id in agents:
        trace = trace_beliefs(agent_id, suite, designs, outcomes, grid, seed)
        per_step = calibration(trace, truth)
        per_step["rmse"] = np.sqrt(((trace["mean"] - truth[:, None, :]) ** 2).mean(axis=2))
        row: dict[str, Any] = {
            "agent": agent_id,
            "prior": prior,
            "dims": dims,
            "tasks": tasks,
            "seed": seed,
            "steps": steps,
            "designs": "uniform",
        }
        for measure in MEASURES:
            row[measure] = [stats.mean_summary(per_step[measure][:, t]) for t in range(steps)]
        rows.append(row)
    return rows


def plot(rows: list[dict[str, Any]], path: Path) -> Path:
    cells = list(dict.fromkeys((r["prior"], r["dims"]) for r in rows))
    figure, axes = plt.subplots(2, len(cells), figsize=(4.2 * len(cells), 6.4), squeeze=False)
    for column, (prior, dims) in enumerate(cells):
        top, bottom = axes[:, column]
        for row in (r for r in rows if (r["prior"], r["dims"]) == (prior, dims)):
            steps = np.arange(1, row["steps"] + 1)
            for axis, measure in ((top, "rmse"), (bottom, "coverage")):
                mean = np.array([c["mean"] for c in row[measure]])
                lo, hi = (np.array([c[k] for c in row[measure]]) for k in ("lo", "hi"))
                (line,) = axis.plot(steps, mean, label=row["agent"])
                axis.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2)
        top.set_title(f"{prior} D={dims}, uniform designs")
        top.set_ylabel("RMSE of the predictive mean on the grid")
        coverage_axis(bottom)
        bottom.set_xlabel("observations")
    for axis in axes[:, 0]:
        axis.legend(fontsize=7)
    return save_figure(figure, path)


def table(rows: list[dict[str, Any]]) -> Table:
    out = Table(title="belief fit on uniform designs: means after 5 / 10 / T observations")
    for column in ("cell", "agent", "RMSE", "95% coverage", "NLL"):
        out.add_column(column)
    for r in rows:
        out.add_row(
            f"{r['prior']} D={r['dims']}",
            r["agent"],
            *(means_at(r, measure) for measure in ("rmse", "coverage", "belief_nll")),
        )
    return out


def main(
    tasks: Annotated[int, typer.Option(help="campaigns per cell")] = DEFAULT_TASKS,
    seed: Annotated[int, typer.Option(help="task seed (the evaluation's held-out one)")] = SEED,
    json_path: Annotated[Path, typer.Option("--json")] = Path("benchmarks/results/belief_fit.json"),
    plot_path: Annotated[Path, typer.Option("--plot")] = Path("benchmarks/results/belief_fit.png"),
) -> None:
    run_cells("belief_fit", cell_rows, table, plot, tasks, seed, json_path, plot_path)


if __name__ == "__main__":
    typer.run(main)
