"""Evaluation of the trained VariBAsED agents against the baselines, beside the issue targets.

Cells (held-out tasks: the harness draws them from seeds the training never used, see
``agents/training/train.py`` HELD_OUT_SEED and the harness ``--seed``):

- ``fourier`` and ``gp``, D in {1, 2, 4}, T = 20: ``varibased`` in ``best_found`` and in
  ``cumulative`` mode, ``gp-ei``, ``gp-ucb``, ``random``;
- bandit k in {2, 3, 5}, T in {10, 20, 50}: ``varibased-bandit`` against ``thompson``,
  ``bayes-ucb`` and the exact Bayes-optimal DP (Bayes regret = DP value - expected reward).

Every cell is one ``benchmarks.harness.run_benchmark`` call (same tasks and keys for every
agent, 99% BCa intervals from ``benchmarks.stats``); plots come from ``benchmarks.plots``.
Run ``python -m benchmarks.agents --help``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from agents import registry
from benchmarks.harness import DEFAULT_TASKS, QUICK_TASKS, results_table, run_benchmark
from benchmarks.plots import write_plots

CONTINUOUS = [(prior, d) for prior in ("fourier", "gp") for d in (1, 2, 4)]
BANDITS = [(k, t) for k in (2, 3, 5) for t in (10, 20, 50)]
GP_BASELINES = ["gp-ei", "gp-ucb", "random"]
BANDIT_BASELINES = ["thompson", "bayes-ucb", "bayes-optimal-bandit"]
SEED = 20_261_213  # task seed of the evaluation: never a training seed


def continuous_cell(prior: str, dims: int, tasks: int, console: Console) -> list[dict[str, Any]]:
    best_found = run_benchmark(
        ["varibased", *GP_BASELINES],
        prior,
        dims=dims,
        steps=20,
        tasks=tasks,
        seed=SEED,
        reward="best_found",
        console=console,
    )
    cumulative = run_benchmark(
        ["varibased"],
        prior,
        dims=dims,
        steps=20,
        tasks=tasks,
        seed=SEED,
        reward="cumulative",
        console=console,
    )
    for row in cumulative["results"]:
        row["agent"] = "varibased[cumulative]"
    return best_found["results"] + cumulative["results"]


def bandit_cell(arms: int, steps: int, tasks: int, console: Console) -> list[dict[str, Any]]:
    report = run_benchmark(
        ["varibased-bandit", *BANDIT_BASELINES],
        "bandit",
        arms=arms,
        steps=steps,
        tasks=tasks,
        seed=SEED,
        reward="cumulative",
        console=console,
    )
    return report["results"]


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets per cell, with the measured ratio and whether it is met."""
    out = []
    cells: dict[tuple, dict[str, dict]] = {}
    for row in rows:
        key = (row["prior"], row.get("dims"), row.get("arms"), row["steps"])
        cells.setdefault(key, {})[row["agent"]] = row
    for (prior, dims, arms, steps), by_agent in cells.items():
        if prior == "bandit" and "varibased-bandit" in by_agent and arms == 2 and steps == 50:
            # regret against the best arm, relative to that of the Bayes-optimal DP policy
            ours = by_agent["varibased-bandit"]["cumulative_regret"]["mean"]
            dp = by_agent.get("bayes-optimal-bandit", {}).get("cumulative_regret", {}).get("mean")
            out.append(
                {
                    "cell": "bandit k=2 T=50",
                    "target": "regret <= 1.05 x Bayes-optimal regret",
                    "varibased": ours,
                    "reference": dp,
                    "met": dp is not None and ours <= 1.05 * dp,
                }
            )
        if prior in ("fourier", "gp") and "varibased[cumulative]" in by_agent:
            gp = min(
                by_agent[a]["cumulative_regret"]["mean"]
                for a in ("gp-ei", "gp-ucb")
                if a in by_agent
            )
            ours = by_agent["varibased[cumulative]"]["cumulative_regret"]["mean"]
            out.append(
                {
                    "cell": f"{prior} D={dims}",
                    "target": "cum. regret <= 0.8 x best GP",
                    "varibased": ours,
                    "reference": gp,
                    "met": ours <= 0.8 * gp,
                }
            )
            ours = by_agent["varibased"]["simple_regret"]["10"]["median"]
            ei = by_agent["gp-ei"]["simple_regret"]["10"]["median"]
            out.append(
                {
                    "cell": f"{prior} D={dims}",
                    "target": "median simple regret@10 <= GP-EI",
                    "varibased": ours,
                    "reference": ei,
                    "met": ours <= ei,
                }
            )
    return out


def main(
    tasks: Annotated[int | None, typer.Option(help=f"campaigns per cell [{DEFAULT_TASKS}]")] = None,
    quick: Annotated[bool, typer.Option(help=f"{QUICK_TASKS} tasks, first cells only")] = False,
    continuous: Annotated[bool, typer.Option(help="run the fourier/gp cells")] = True,
    bandits: Annotated[bool, typer.Option(help="run the bandit cells")] = True,
    json_path: Annotated[Path, typer.Option("--json")] = Path("results/agents.json"),
    plots: Annotated[Path, typer.Option("--plots")] = Path("results/agents"),
) -> None:
    """Run the evaluation cells whose trained agent is shipped; table, JSON and PNG plots."""
    console = Console()
    tasks = tasks or (QUICK_TASKS if quick else DEFAULT_TASKS)
    hosted = set(registry.agent_ids())
    rows: list[dict[str, Any]] = []
    if continuous and "varibased" in hosted:
        for prior, dims in CONTINUOUS[:1] if quick else CONTINUOUS:
            rows += continuous_cell(prior, dims, tasks, console)
            console.print(results_table({"results": rows[-5:], "confidence": 0.99}))
    if bandits and "varibased-bandit" in hosted:
        for arms, steps in [(2, 50)] if quick else BANDITS:
            rows += bandit_cell(arms, steps, tasks, console)
            console.print(results_table({"results": rows[-4:], "confidence": 0.99}))
    checks = targets(rows)
    table = Table("cell", "target", "varibased", "reference", "met")
    for c in checks:
        table.add_row(
            c["cell"],
            c["target"],
            f"{c['varibased']:.4f}",
            "-" if c["reference"] is None else f"{c['reference']:.4f}",
            str(c["met"]),
        )
    console.print(table)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps({"results": rows, "targets": checks}, indent=1) + "\n")
    cells: dict[tuple, list] = {}
    for row in rows:
        cells.setdefault((row["prior"], row.get("dims"), row.get("arms"), row["steps"]), []).append(
            row
        )
    for cell_rows in cells.values():
        write_plots(cell_rows, plots)
    console.print(f"wrote {json_path} and plots under {plots}/")


if __name__ == "__main__":
    typer.run(main)
