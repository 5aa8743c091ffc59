"""The gridworld cell of the agent evaluation: the shipped ``rl2-gridworld`` agent beside the
exact-belief explorer, random moves and the known-goal oracle, on fresh task seeds.

Metrics per agent (99% BCa intervals over tasks): first-episode success (the goal reached
within episode 1's time limit), beside the most any policy can reach (10 steps land on at
most 10 of the 24 tiles the goal may be on: 0.417), and the return over episodes 2-6
against the oracle's shortest path on the same tasks. Also the source's Fig. 2.2 on its own
grid: entropy and consecutive KL of the post-hoc Laplace belief of the trained agent, per
step, both variants. The 5 x 5 prior has only 25 x 24 = 600 (start, goal) pairs, so
training has seen every task: "held out" here means fresh seeds, as in the source.

    python -m benchmarks.gridworld [--tasks 128] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import jax
import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from agents.baselines.gridworld import explorer, explorer_carry, random_moves
from agents.networks.model import initial_carry
from agents.training.gridworld import (
    CHECKPOINT,
    evaluate_policy,
    held_out_tasks,
    laplace_trace,
    load_checkpoint,
    network_policy,
    play_many,
)
from benchmarks.plots import plt, save_figure  # pyplot on the file-only Agg backend
from benchmarks.stats import mean_summary

SEED = 20_261_213  # the evaluation's task seed (benchmarks.agents.SEED): never a training seed
TARGET_SUCCESS, TARGET_LATER = 0.9, 0.9  # the first-episode and episodes 2-6 targets


def gridworld_cell(tasks: int = 128, checkpoint: Path = CHECKPOINT) -> list[dict[str, Any]]:
    """One row per agent; the oracle's return on the same tasks is in every row."""
    config, params = load_checkpoint(checkpoint)
    env = config.env()
    task_batch = held_out_tasks(config, tasks, seed=SEED)
    agents = {
        "rl2-gridworld": (network_policy(config, params), initial_carry(config.network())),
        "rl2-gridworld[greedy]": (
            network_policy(config, params, greedy=True),
            initial_carry(config.network()),
        ),
        "explorer (exact belief)": (explorer, explorer_carry(config.size)),
        "random": (random_moves, ()),
    }
    rows = []
    for name, (policy, carry) in agents.items():
        result = evaluate_policy(env, policy, carry, task_batch, jax.random.key(SEED + 1))
        oracle_later = float(result["oracle_later_return"].mean())
        later = mean_summary(result["later_return"])
        rows.append(
            {
                "agent": name,
                "prior": "gridworld",
                "size": config.size,
                "time_limit": config.time_limit,
                "episodes": config.episodes,
                "tasks": tasks,
                "seed": SEED,
                "first_episode_success": mean_summary(result["first_episode_success"]),
                "first_episode_success_bound": env.first_episode_success_bound,
                "later_return": later,
                "oracle_later_return": oracle_later,
                "later_fraction_of_oracle": {k: v / oracle_later for k, v in later.items()},
                "episode_return": [
                    mean_summary(result["episode_returns"][:, e]) for e in range(env.episodes)
                ],
                "oracle_episode_return": float(result["oracle_episode_return"].mean()),
            }
        )
    return rows


def laplace_diagnostics(tasks: int = 128, checkpoint: Path = CHECKPOINT) -> dict[str, Any]:
    """Mean Laplace entropy and consecutive KL per step over the tasks still running, for
    the ``markov`` and ``stationary`` (window 5) variants, on the agent's own rollouts."""
    config, params = load_checkpoint(checkpoint)
    env = config.env()
    task_batch = held_out_tasks(config, tasks, seed=SEED)
    policy, carry = network_policy(config, params), initial_carry(config.network())
    played = jax.jit(lambda t, k: play_many(env, policy, carry, t, k))(
        task_batch, jax.random.key(SEED + 2)
    )
    live = ~np.asarray(played.inputs.over)
    result: dict[str, Any] = {"tasks": tasks, "live_tasks": live.sum(0).tolist()}
    for variant, window in (("markov", 1), ("stationary", 5)):
        trace = jax.jit(
            jax.vmap(lambda p, v=variant, w=window: laplace_trace(config, params, p, v, w))
        )(played)
        result[variant] = {
            "window": window,
            **{
                name: (np.where(live, np.asarray(values), 0).sum(0) / live.sum(0)).tolist()
                for name, values in trace._asdict().items()
            },
        }
    return result


def plot_laplace(diagnostics: dict[str, Any], time_limit: int, path: Path) -> Path:
    """Entropy (top) and consecutive KL (bottom, log scale) against the step of the task."""
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True)
    for variant in ("markov", "stationary"):
        entropy = diagnostics[variant]["entropy"]
        steps = range(1, len(entropy) + 1)
        top.plot(steps, entropy, label=f"{variant} (window {diagnostics[variant]['window']})")
        bottom.plot(steps[1:], diagnostics[variant]["consecutive_kl"][1:], label=variant)
    for axes in (top, bottom):
        for boundary in range(time_limit, len(entropy), time_limit):
            axes.axvline(boundary + 0.5, color="grey", linewidth=0.5)
    top.set_ylabel("Laplace entropy (nats)")
    bottom.set_ylabel("consecutive KL (nats)")
    bottom.set_yscale("log")
    bottom.set_xlabel("step of the task (grey: time-limit episode ends)")
    top.set_title(f"rl2-gridworld post-hoc Laplace belief, {diagnostics['tasks']} tasks")
    top.legend(fontsize=8)
    return save_figure(figure, path)


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's two gridworld targets for the trained agent."""
    ours = next(r for r in rows if r["agent"] == "rl2-gridworld")
    success = ours["first_episode_success"]["mean"]
    fraction = ours["later_fraction_of_oracle"]["mean"]
    bound = ours["first_episode_success_bound"]
    return [
        {
            "cell": "gridworld 5x5",
            "agent": "rl2-gridworld",
            "target": f"first-episode success >= {TARGET_SUCCESS}",
            "value": success,
            "reference": TARGET_SUCCESS,
            "met": success >= TARGET_SUCCESS,
            # above what any policy reaches on this prior: the target cannot be met here
            "bound_any_policy": bound,
            "fraction_of_bound": success / bound,
        },
        {
            "cell": "gridworld 5x5",
            "agent": "rl2-gridworld",
            "target": f"episodes 2-6 return >= {TARGET_LATER} x oracle",
            "value": fraction,
            "reference": TARGET_LATER,
            "met": fraction >= TARGET_LATER,
        },
    ]


def plot_episode_returns(rows: list[dict[str, Any]], path: Path) -> Path:
    """Mean return per episode with its 99% band, one line per agent, the oracle dashed."""
    figure, axes = plt.subplots(figsize=(6.4, 4.2))
    episodes = range(1, rows[0]["episodes"] + 1)
    for row in rows:
        curve = row["episode_return"]
        (line,) = axes.plot(episodes, [c["mean"] for c in curve], marker="o", label=row["agent"])
        axes.fill_between(
            episodes, [c["lo"] for c in curve], [c["hi"] for c in curve],
            color=line.get_color(), alpha=0.2,
        )  # fmt: skip
    oracle = rows[0]["oracle_episode_return"]
    axes.axhline(oracle, color="black", linestyle="--", label="oracle (known goal)")
    axes.set_xlabel("episode")
    axes.set_ylabel("return (mean, 99% BCa band)")
    axes.set_title(f"gridworld {rows[0]['size']}x{rows[0]['size']}, {rows[0]['tasks']} tasks")
    axes.legend(fontsize=8)
    return save_figure(figure, path)


def results_table(rows: list[dict[str, Any]]) -> Table:
    bound = rows[0]["first_episode_success_bound"]
    table = Table("agent", f"success ep. 1 (any policy <= {bound:.3f})", "return ep. 2-6",
                  "x oracle", title=f"gridworld, {rows[0]['tasks']} tasks, 99% BCa")  # fmt: skip
    for row in rows:
        s, later, frac = (row["first_episode_success"], row["later_return"],
                          row["later_fraction_of_oracle"])  # fmt: skip
        table.add_row(
            row["agent"],
            f"{s['mean']:.3f} [{s['lo']:.3f}, {s['hi']:.3f}]",
            f"{later['mean']:.3f} [{later['lo']:.3f}, {later['hi']:.3f}]",
            f"{frac['mean']:.3f} [{frac['lo']:.3f}, {frac['hi']:.3f}]",
        )
    return table


def main(
    tasks: Annotated[int, typer.Option(help="tasks (fresh seeds)")] = 128,
    json_path: Annotated[Path, typer.Option("--json")] = Path("benchmarks/results/gridworld.json"),
    plot: Annotated[Path, typer.Option("--plot")] = Path("benchmarks/results/gridworld.png"),
) -> None:
    """Run the gridworld cell alone; table, JSON and the per-episode plot."""
    rows = gridworld_cell(tasks)
    console = Console()
    console.print(results_table(rows))
    diagnostics = laplace_diagnostics(tasks)
    report = {"results": rows, "targets": targets(rows), "laplace": diagnostics}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=1, default=float) + "\n")
    plot_episode_returns(rows, plot)
    laplace_plot = plot.with_name(f"{plot.stem}_laplace.png")
    plot_laplace(diagnostics, rows[0]["time_limit"], laplace_plot)
    console.print(f"wrote {json_path}, {plot} and {laplace_plot}")


if __name__ == "__main__":
    typer.run(main)
