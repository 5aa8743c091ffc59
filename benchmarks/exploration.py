"""Does an agent stop exploring too early? Per step of its campaigns, on held-out tasks:

- ``proposal``: the regret of the experiment it proposed;
- ``belief_argmax``: the regret of the point its belief ranks best when it proposes (the
  argmax of the predictive mean over a grid: 256 points in 1-D, 1,024 uniform ones above);
- ``simple``: the regret of the best experiment so far;
- ``exploit_share``: the fraction of campaigns whose proposal lies within ``NEAR`` (sup norm,
  unit-cube frame) of that argmax, i.e. that exploit what the belief already holds.

An agent whose proposals sit on its belief's argmax while that argmax's regret stays high
has settled on a local optimum: more planning cannot help it, a better-calibrated belief
(or a policy that values information more) can. Means with 99% BCa intervals per step;
JSON and one PNG (regrets on top, the exploit share below, one column per cell).

    python -m benchmarks.exploration [--tasks 128] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import json
import time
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
    argmax, and whether the proposal exploits that argmax."""
    agent = resolve_agent(agent_id)
    argmax_index = np.zeros((suite.size, steps), int)
    near = np.zeros((suite.size, steps), bool)

    def inspect(t: int, beliefs: list, points: np.ndarray) -> None:
        for i, (space, belief) in enumerate(zip(suite.spaces, beliefs, strict=True)):
            argmax_index[i, t] = int(np.argmax(agent.summarize(space, belief, grid).mean))
        near[:, t] = np.abs(points - grid[argmax_index[:, t]]).max(axis=1) <= NEAR

    run = run_agent(agent, suite, steps, seed, reward="cumulative", inspect=inspect)
    return {"values": run.values, "argmax_index": argmax_index, "near": near}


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
        for name, regret in regrets.items():
            row[name] = [stats.mean_summary(regret[:, t]) for t in range(steps)]
        row["exploit_share"] = trace["near"].mean(axis=0).tolist()
        rows.append(row)
    return rows


def plot(rows: list[dict[str, Any]], path: Path) -> Path:
    cells = list(dict.fromkeys((r["prior"], r["dims"]) for r in rows))
    figure, axes = plt.subplots(2, len(cells), figsize=(4.2 * len(cells), 6.4), squeeze=False)
    styles = {"proposal": "-", "belief_argmax": "--", "simple": ":"}
    for column, (prior, dims) in enumerate(cells):
        top, bottom = axes[0, column], axes[1, column]
        for row in (r for r in rows if (r["prior"], r["dims"]) == (prior, dims)):
            steps = np.arange(1, row["steps"] + 1)
            colour = None
            for measure, style in styles.items():
                mean = [c["mean"] for c in row[measure]]
                (line,) = top.plot(
                    steps, mean, style, color=colour, label=f"{row['agent']} {measure}"
                )
                colour = line.get_color()
            bottom.plot(steps, row["exploit_share"], color=colour, label=row["agent"])
        top.set_title(f"{prior} D={dims}")
        top.set_ylabel("mean regret")
        bottom.set_ylabel(f"share within {NEAR} of the belief argmax")
        bottom.set_ylim(0, 1)
        bottom.set_xlabel("experiment")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    return save_figure(figure, path)


def table(rows: list[dict[str, Any]]) -> Table:
    out = Table(title="exploration (cumulative mode): mean regret at t = 5 / 10 / T")
    for column in ("cell", "agent", "proposal", "belief argmax", "best so far", "exploit share"):
        out.add_column(column)
    for r in rows:
        shown = [t for t in (5, 10) if t < r["steps"]] + [r["steps"]]
        at = lambda measure, r=r, shown=shown: " / ".join(
            f"{r[measure][t - 1]['mean']:.3f}" for t in shown
        )
        out.add_row(
            f"{r['prior']} D={r['dims']}",
            r["agent"],
            at("proposal"),
            at("belief_argmax"),
            at("simple"),
            f"{np.mean(r['exploit_share'][shown[0] - 1 :]):.2f} (t >= {shown[0]})",
        )
    return out


def main(
    tasks: Annotated[int, typer.Option(help="campaigns per cell")] = DEFAULT_TASKS,
    seed: Annotated[int, typer.Option(help="task seed (the evaluation's held-out one)")] = SEED,
    json_path: Annotated[Path, typer.Option("--json")] = Path(
        "benchmarks/results/exploration.json"
    ),
    plot_path: Annotated[Path, typer.Option("--plot")] = Path("benchmarks/results/exploration.png"),
) -> None:
    console = Console()
    start = time.perf_counter()
    rows = []
    for prior, dims in CELLS:
        rows += cell_rows(prior, dims, tasks, seed)
        console.log(f"{prior} D={dims} done")
    console.print(table(rows))
    report = {
        "results": rows,
        "near": NEAR,
        "confidence": stats.CONFIDENCE,
        "command": f"python -m benchmarks.exploration --tasks {tasks} --seed {seed}",
        "wall_s": round(time.perf_counter() - start, 1),
    }
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=1) + "\n")
    console.print(f"wrote {json_path} and {plot(rows, plot_path)}")


if __name__ == "__main__":
    typer.run(main)
