"""Evaluation of the trained agents (VariBAsED, RL^2) against the baselines, beside the issue
targets.

Cells (held-out tasks: the harness draws them from seeds the training never used, see
``agents/training/train.py`` HELD_OUT_SEED and the harness ``--seed``):

- ``fourier`` and ``gp``, D in {1, 2, 4}, T = 20: ``varibased`` and ``rl2`` in ``best_found``
  mode beside ``gp-ei``, ``gp-ucb`` and ``random``, then ``varibased[cumulative]`` (and
  ``rl2[cumulative]`` when its model card lists that mode and the hosted agent takes the
  harness's reward setting) on the same tasks in ``cumulative`` mode;
- bandit k in {2, 3, 5}, T in {10, 20, 50}: ``varibased-bandit`` against ``thompson``,
  ``bayes-ucb`` and the exact Bayes-optimal DP (Bayes regret = DP value - expected reward);
- gridworld 5 x 5, 6 episodes: ``rl2-gridworld`` against the exact-belief explorer, random
  moves and the known-goal oracle (``benchmarks.gridworld``).

Every cell is one ``benchmarks.harness.run_benchmark`` call per reward mode (same tasks and
keys for every agent, 99% BCa intervals from ``benchmarks.stats``); plots come from
``benchmarks.plots``: regret curves per cell, and each trained agent's learning curve (the
held-out metrics of its model card against env steps and wall-clock).
Run ``python -m benchmarks.agents --help``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from agents import registry
from agents.base import configure_belief
from agents.baselines import bayes_optimal
from agents.space import DesignSpace
from benchmarks import gridworld as grid
from benchmarks.harness import DEFAULT_TASKS, QUICK_TASKS, results_table, run_benchmark
from benchmarks.plots import held_out_points, plot_learning_curve, plot_simple_regret, stem

CONTINUOUS = [(prior, d) for prior in ("fourier", "gp") for d in (1, 2, 4)]
BANDITS = [(k, t) for k in (2, 3, 5) for t in (10, 20, 50)]
GP_BASELINES = ["gp-ei", "gp-ucb", "random"]
BANDIT_BASELINES = ["thompson", "bayes-ucb", "bayes-optimal-bandit"]
TRAINED_CONTINUOUS = ["varibased", "rl2"]
CARDS = Path(registry.__file__).resolve().parent / "checkpoints"
SEED = 20_261_213  # task seed of the evaluation: never a training seed
JSON_DIGITS = 4  # significant digits kept in the JSON: it holds every task's regrets


def model_card(agent_id: str) -> dict[str, Any] | None:
    path = CARDS / f"{agent_id}.json"
    return json.loads(path.read_text()) if path.exists() else None


def card_reward_modes(card: dict[str, Any]) -> list[str]:
    """The reward modes a model card lists under ``prior`` (VariBAsED and RL^2 cards alike)."""
    return list(card.get("prior", {}).get("reward_modes", []))


def takes_reward_setting(agent_id: str, dims: int) -> bool:
    """Whether the hosted agent's belief carries the ``reward`` key the harness sets; an agent
    without it would run its default mode under a ``cumulative`` label."""
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(dims)]
    )
    agent = registry.get_agent(agent_id)
    return configure_belief(agent.init_belief(space, 0), 20, "cumulative")[1]


def cumulative_agents(hosted: set[str], dims: int) -> tuple[list[str], list[dict[str, str]]]:
    """Trained agents that get a ``[cumulative]`` row, and why the others do not."""
    chosen, skipped = [], []
    for agent_id in TRAINED_CONTINUOUS:
        card = model_card(agent_id) if agent_id in hosted else None
        if card is None or "cumulative" not in card_reward_modes(card):
            continue
        if takes_reward_setting(agent_id, dims):
            chosen.append(agent_id)
        else:
            reason = "card lists the cumulative mode, but the hosted agent has no 'reward' key"
            skipped.append({"agent": f"{agent_id}[cumulative]", "reason": reason})
    return chosen, skipped


def continuous_cell(
    prior: str, dims: int, tasks: int, hosted: set[str], console: Console
) -> tuple[list[dict[str, Any]], list[dict[str, str]]]:
    """Rows of one fourier/gp cell, and the trained rows left out with the reason."""
    trained = [a for a in TRAINED_CONTINUOUS if a in hosted]
    best_found = run_benchmark(
        [*trained, *GP_BASELINES],
        prior,
        dims=dims,
        steps=20,
        tasks=tasks,
        seed=SEED,
        reward="best_found",
        console=console,
    )
    in_cumulative, skipped = cumulative_agents(hosted, dims)
    if not in_cumulative:
        return best_found["results"], skipped
    cumulative = run_benchmark(
        in_cumulative,
        prior,
        dims=dims,
        steps=20,
        tasks=tasks,
        seed=SEED,
        reward="cumulative",
        console=console,
    )
    for row in cumulative["results"]:
        row["agent"] = f"{row['agent']}[cumulative]"
    return best_found["results"] + cumulative["results"], skipped


def bandit_cell(arms: int, steps: int, tasks: int, console: Console) -> list[dict[str, Any]]:
    """The bandit agents of one cell; the exact DP only where it is tractable (not k=5,
    T=50), its value being the reference of the Bayes regret either way where known."""
    agents = ["varibased-bandit", *BANDIT_BASELINES]
    if not bayes_optimal.tractable(arms, steps):
        agents.remove("bayes-optimal-bandit")
    report = run_benchmark(
        agents,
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
                    "agent": "varibased-bandit",
                    "target": "regret <= 1.05 x Bayes-optimal regret",
                    "value": ours,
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
                    "agent": "varibased[cumulative]",
                    "target": "cum. regret <= 0.8 x best GP",
                    "value": ours,
                    "reference": gp,
                    "met": ours <= 0.8 * gp,
                }
            )
            ours = by_agent["varibased"]["simple_regret"]["10"]["median"]
            ei = by_agent["gp-ei"]["simple_regret"]["10"]["median"]
            out.append(
                {
                    "cell": f"{prior} D={dims}",
                    "agent": "varibased",
                    "target": "median simple regret@10 <= GP-EI",
                    "value": ours,
                    "reference": ei,
                    "met": ours <= ei,
                }
            )
    return out


def learning_curves(hosted: set[str], directory: Path) -> dict[str, str]:
    """One learning-curve plot per trained continuous agent whose card has held-out points;
    returns, per agent, the file written or why there is none."""
    written = {}
    for agent_id in TRAINED_CONTINUOUS:
        card = model_card(agent_id) if agent_id in hosted else None
        points = held_out_points(card.get("learning_curve", [])) if card else []
        if not points:
            written[agent_id] = "no held-out metric in the model card's learning_curve"
            continue
        directory.mkdir(parents=True, exist_ok=True)
        path = plot_learning_curve(agent_id, points, directory / f"learning_curve_{agent_id}.png")
        written[agent_id] = str(path)
    return written


def rounded(value: Any) -> Any:
    """``value`` with every float cut to ``JSON_DIGITS`` significant digits."""
    if isinstance(value, float):
        return float(f"{value:.{JSON_DIGITS}g}")
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [rounded(v) for v in value]
    return value


def write_report(report: dict[str, Any], json_path: Path, plots: Path) -> None:
    """Compact JSON of the report and one simple-regret plot per cell (latencies stay in the
    JSON and the tables)."""
    cells: dict[str, list[dict[str, Any]]] = {}
    for row in report["results"]:
        cells.setdefault(stem(row), []).append(row)
    plots.mkdir(parents=True, exist_ok=True)
    for name, cell_rows in cells.items():
        plot_simple_regret(cell_rows, plots / f"simple_regret_{name}.png")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(rounded(report), separators=(",", ":")) + "\n")


def main(
    tasks: Annotated[int | None, typer.Option(help=f"campaigns per cell [{DEFAULT_TASKS}]")] = None,
    quick: Annotated[bool, typer.Option(help=f"{QUICK_TASKS} tasks, first cells only")] = False,
    continuous: Annotated[bool, typer.Option(help="run the fourier/gp cells")] = True,
    bandits: Annotated[bool, typer.Option(help="run the bandit cells")] = True,
    gridworld: Annotated[bool, typer.Option(help="run the gridworld cell")] = True,
    json_path: Annotated[Path, typer.Option("--json")] = Path("benchmarks/results/agents.json"),
    plots: Annotated[Path, typer.Option("--plots")] = Path("benchmarks/results/agents"),
) -> None:
    """Run the evaluation cells whose trained agent is shipped; table, JSON and PNG plots."""
    console = Console()
    tasks = tasks or (QUICK_TASKS if quick else DEFAULT_TASKS)
    hosted = set(registry.agent_ids())
    rows: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    started = time.monotonic()
    if continuous and "varibased" in hosted:
        for prior, dims in CONTINUOUS[:1] if quick else CONTINUOUS:
            cell_rows, left_out = continuous_cell(prior, dims, tasks, hosted, console)
            rows += cell_rows
            skipped += [{**s, "cell": f"{prior} D={dims}"} for s in left_out]
            console.print(results_table({"results": cell_rows, "confidence": 0.99}))
    if bandits and "varibased-bandit" in hosted:
        for arms, steps in [(2, 50)] if quick else BANDITS:
            cell_rows = bandit_cell(arms, steps, tasks, console)
            rows += cell_rows
            console.print(results_table({"results": cell_rows, "confidence": 0.99}))
    grid_rows = []
    if gridworld and grid.CHECKPOINT.exists():
        grid_rows = grid.gridworld_cell(tasks)
        console.print(grid.results_table(grid_rows))
        grid.plot_episode_returns(grid_rows, plots / "gridworld_episode_returns.png")
    for left_out in skipped:
        console.print(f"[yellow]no {left_out['agent']} row in {left_out['cell']}:[/yellow] "
                      f"{left_out['reason']}")  # fmt: skip
    checks = targets(rows) + (grid.targets(grid_rows) if grid_rows else [])
    table = Table("cell", "agent", "target", "value", "reference", "met")
    for c in checks:
        table.add_row(
            c["cell"],
            c["agent"],
            c["target"],
            f"{c['value']:.4f}",
            "-" if c["reference"] is None else f"{c['reference']:.4f}",
            str(c["met"]),
        )
    console.print(table)
    curves = learning_curves(hosted, plots) if continuous else {}
    report = {
        "results": rows,
        "gridworld": grid_rows,
        "targets": checks,
        "skipped": skipped,
        "learning_curves": curves,
        "wall_s": round(time.monotonic() - started, 1),
    }
    write_report(report, json_path, plots)
    console.print(f"wrote {json_path} and plots under {plots}/")


if __name__ == "__main__":
    typer.run(main)
