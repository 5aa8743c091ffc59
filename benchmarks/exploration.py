"""Does an agent stop exploring too early? Per step of its campaigns, on held-out tasks:

- ``proposal``: the regret of the experiment it proposed;
- ``belief_argmax``: the regret of the point its belief ranks best when it proposes (the
  argmax of the predictive mean over a grid: 256 points in 1-D, 1,024 uniform ones above);
- ``simple``: the regret of the best experiment so far;
- ``exploit_share``: the fraction of campaigns whose proposal lies within ``NEAR`` (sup norm,
  unit-cube frame) of that argmax, i.e. that exploit what the belief already holds;
- ``belief_nll``: the mean negative log predictive density of the true noise-free values on
  the grid under the belief's predictive (a Gaussian per point), and ``coverage``: the share
  of grid points whose true value lies inside the predictive's central 95% interval. A
  calibrated belief covers about 0.95; one that covers far less is overconfident, and an
  overconfident belief sees little to gain from exploring.

An agent whose proposals sit on its belief's argmax while that argmax's regret stays high
has settled on a local optimum: more planning cannot help it, a better-calibrated belief
(or a policy that values information more) can. Means with 99% BCa intervals per step;
JSON and one PNG (regrets on top, the exploit share below, one column per cell).

    python -m benchmarks.exploration [--tasks 128] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import jax.numpy as jnp
import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from benchmarks import stats
from benchmarks.agents import SEED
from benchmarks.harness import DEFAULT_TASKS, Suite, build_suite, resolve_agent, run_agent
from benchmarks.plots import plt, save_figure

CELLS = [("fourier", 1), ("gp", 1), ("fourier", 2), ("gp", 2)]
AGENTS = ["varibased", "gp-ucb"]  # in cumulative mode: the reward the 0.8x target is set in
STEPS = 20
NEAR = 0.05
Z95 = 1.959964  # half-width of the central 95% interval of a standard normal


def query_grid(dims: int) -> np.ndarray:
    if dims == 1:
        return np.linspace(0.0, 1.0, 256)[:, None]
    return np.random.default_rng(0).uniform(size=(1024, dims))


def grid_values(suite: Suite, grid: np.ndarray) -> np.ndarray:
    """Noise-free value of every grid point on every task [N, G]."""
    points = jnp.asarray(grid, jnp.float32)
    return np.stack(
        [suite.values(jnp.broadcast_to(p, (suite.size, p.shape[0]))) for p in points], 1
    )


def trace_agent(
    agent_id: str, suite: Suite, grid: np.ndarray, steps: int, seed: int
) -> dict[str, np.ndarray]:
    """One campaign per task; per step [N, T]: values of the proposals and of the belief's
    argmax, and whether the proposal exploits that argmax; per step [N, T, G]: the belief's
    predictive mean and std on the grid."""
    agent = resolve_agent(agent_id)
    mean = np.zeros((suite.size, steps, len(grid)))
    std = np.zeros((suite.size, steps, len(grid)))
    near = np.zeros((suite.size, steps), bool)

    def inspect(t: int, beliefs: list, points: np.ndarray) -> None:
        for i, (space, belief) in enumerate(zip(suite.spaces, beliefs, strict=True)):
            summary = agent.summarize(space, belief, grid)
            mean[i, t], std[i, t] = summary.mean, summary.std
        argmax = grid[np.argmax(mean[:, t], axis=1)]
        near[:, t] = np.abs(points - argmax).max(axis=1) <= NEAR

    run = run_agent(agent, suite, steps, seed, reward="cumulative", inspect=inspect)
    return {
        "values": run.values,
        "argmax_index": np.argmax(mean, axis=2),
        "near": near,
        "mean": mean,
        "std": std,
    }


def calibration(trace: dict[str, np.ndarray], on_grid: np.ndarray) -> dict[str, np.ndarray]:
    """Per campaign and step [N, T]: the grid-mean NLL of the true values under the belief's
    Gaussian predictive, and the share of grid points inside its central 95% interval."""
    truth = on_grid[:, None, :]
    std = np.maximum(trace["std"], 1e-6)  # an exactly interpolating GP has std 0 at its data
    z = (truth - trace["mean"]) / std
    nll = 0.5 * z**2 + np.log(std) + 0.5 * np.log(2 * np.pi)
    return {"belief_nll": nll.mean(axis=2), "coverage": (np.abs(z) <= Z95).mean(axis=2)}


def cell_rows(
    prior: str, dims: int, tasks: int, seed: int, steps: int = STEPS, agents=AGENTS
) -> list[dict[str, Any]]:
    suite = build_suite(prior, dims=dims, arms=2, steps=steps, tasks=tasks, seed=seed)
    grid = query_grid(dims)
    on_grid = grid_values(suite, grid)
    traces = {agent_id: trace_agent(agent_id, suite, grid, steps, seed) for agent_id in agents}
    # As the harness does: the prior's optimum, raised to anything an agent or the grid found.
    found = [t["values"].max(axis=1) for t in traces.values()]
    optimum = np.max([suite.optimum, on_grid.max(axis=1), *found], axis=0)[:, None]
    rows = []
    for agent_id, trace in traces.items():
        argmax_values = np.take_along_axis(on_grid, trace["argmax_index"], axis=1)
        regrets = {
            "proposal": optimum - trace["values"],
            "belief_argmax": optimum - argmax_values,
            "simple": optimum - np.maximum.accumulate(trace["values"], axis=1),
        }
        row: dict[str, Any] = {
            "agent": agent_id,
            "prior": prior,
            "dims": dims,
            "tasks": tasks,
            "seed": seed,
            "steps": steps,
            "reward": "cumulative",
        }
        for name, per_step in (regrets | calibration(trace, on_grid)).items():
            row[name] = [stats.mean_summary(per_step[:, t]) for t in range(steps)]
        row["exploit_share"] = trace["near"].mean(axis=0).tolist()
        rows.append(row)
    return rows


def shown_steps(row: dict[str, Any]) -> list[int]:
    """The steps a table shows: 5, 10 and the last."""
    return [t for t in (5, 10) if t < row["steps"]] + [row["steps"]]


def means_at(row: dict[str, Any], measure: str, digits: int = 3) -> str:
    """``"m5 / m10 / mT"``: a per-step measure's means at the shown steps."""
    return " / ".join(f"{row[measure][t - 1]['mean']:.{digits}f}" for t in shown_steps(row))


def coverage_axis(axis) -> None:
    """Label an axis of 95% coverage and mark the share a calibrated belief reaches."""
    axis.set_ylabel("share of the truth inside the 95% interval")
    axis.axhline(0.95, color="grey", linewidth=0.8, linestyle="--")
    axis.set_ylim(0, 1)


def plot(rows: list[dict[str, Any]], path: Path) -> Path:
    cells = list(dict.fromkeys((r["prior"], r["dims"]) for r in rows))
    figure, axes = plt.subplots(3, len(cells), figsize=(4.2 * len(cells), 9.6), squeeze=False)
    styles = {"proposal": "-", "belief_argmax": "--", "simple": ":"}
    for column, (prior, dims) in enumerate(cells):
        top, middle, bottom = axes[:, column]
        for row in (r for r in rows if (r["prior"], r["dims"]) == (prior, dims)):
            steps = np.arange(1, row["steps"] + 1)
            colour = None
            for measure, style in styles.items():
                mean = [c["mean"] for c in row[measure]]
                (line,) = top.plot(
                    steps, mean, style, color=colour, label=f"{row['agent']} {measure}"
                )
                colour = line.get_color()
            middle.plot(steps, row["exploit_share"], color=colour, label=row["agent"])
            coverage = [c["mean"] for c in row["coverage"]]
            bottom.plot(steps, coverage, color=colour, label=row["agent"])
        top.set_title(f"{prior} D={dims}")
        top.set_ylabel("mean regret")
        middle.set_ylabel(f"share within {NEAR} of the belief argmax")
        middle.set_ylim(0, 1)
        coverage_axis(bottom)
        bottom.set_xlabel("experiment")
    for axis in axes[:, 0]:
        axis.legend(fontsize=7)
    return save_figure(figure, path)


def table(rows: list[dict[str, Any]]) -> Table:
    out = Table(title="exploration (cumulative mode): means at t = 5 / 10 / T")
    columns = ("proposal", "belief argmax", "best so far", "exploit share", "NLL", "95% coverage")
    for column in ("cell", "agent", *columns):
        out.add_column(column)
    for r in rows:
        first = shown_steps(r)[0]
        out.add_row(
            f"{r['prior']} D={r['dims']}",
            r["agent"],
            means_at(r, "proposal"),
            means_at(r, "belief_argmax"),
            means_at(r, "simple"),
            f"{np.mean(r['exploit_share'][first - 1 :]):.2f} (t >= {first})",
            means_at(r, "belief_nll", digits=2),
            means_at(r, "coverage", digits=2),
        )
    return out


def run_cells(
    module: str,
    cell_rows: Callable[[str, int, int, int], list[dict[str, Any]]],
    table: Callable[[list[dict[str, Any]]], Table],
    plot: Callable[[list[dict[str, Any]], Path], Path],
    tasks: int,
    seed: int,
    json_path: Path,
    plot_path: Path,
    **extra: Any,
) -> None:
    """Every cell of ``CELLS``: the table, then the JSON report and the plot (the ``main`` of
    this diagnostic and of ``benchmarks.belief_fit``)."""
    console = Console()
    start = time.perf_counter()
    rows = []
    for prior, dims in CELLS:
        rows += cell_rows(prior, dims, tasks, seed)
        console.log(f"{prior} D={dims} done")
    console.print(table(rows))
    report = {
        "results": rows,
        **extra,
        "confidence": stats.CONFIDENCE,
        "command": f"python -m benchmarks.{module} --tasks {tasks} --seed {seed}",
        "wall_s": round(time.perf_counter() - start, 1),
    }
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=1) + "\n")
    console.print(f"wrote {json_path} and {plot(rows, plot_path)}")


def main(
    tasks: Annotated[int, typer.Option(help="campaigns per cell")] = DEFAULT_TASKS,
    seed: Annotated[int, typer.Option(help="task seed (the evaluation's held-out one)")] = SEED,
    json_path: Annotated[Path, typer.Option("--json")] = Path(
        "benchmarks/results/exploration.json"
    ),
    plot_path: Annotated[Path, typer.Option("--plot")] = Path("benchmarks/results/exploration.png"),
) -> None:
    run_cells("exploration", cell_rows, table, plot, tasks, seed, json_path, plot_path, near=NEAR)


if __name__ == "__main__":
    typer.run(main)
