"""Does planning further ahead pay off? One trained checkpoint at several planner budgets.

A trained agent plans its next experiment with belief-SMC: ``particles`` imagined futures,
``depth`` experiments ahead (depth 1 looks one experiment ahead and then trusts the value
head). This plays the same held-out campaigns of every cell (group and reward mode) at each
budget, acting as ``benchmarks.checkpoints`` does (the training preset, the training's
held-out seed unless ``--seed`` is given) but with the hosted agent's share of uniform
prior atoms (``--uniform-share``), and pairs each budget with the card's default budget
task by task: the mean over cells of cumulative and final simple regret, the paired
difference with a 99% BCa interval and a better / worse / tie verdict. The cost of a budget
is the planner's time for one decision of ``ROOTS`` campaigns at once (compiled, median of
``REPEATS`` calls), also as a ratio to the default's, the figure this noisy machine can give.

    python -m benchmarks.planning_budget [agents/checkpoints/varibased.msgpack] \\
        [--budgets 8x1,8x2,8x4,16x1,64x1] [--tasks 128] [--seed S] [--uniform-share U] \\
        [--json F] [--plot F]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.table import Table

from agents.trained.varibased import VariBAsEDAgent, VariBAsEDBanditAgent
from agents.training.acting import act
from agents.training.train import HELD_OUT_SEED, CellRegret
from benchmarks.checkpoints import DEFAULT_TASKS, card_of, compare_cells, held_out, trained
from benchmarks.compare import MEASURES
from benchmarks.plots import plt, save_figure

DEFAULT_CHECKPOINT = Path("agents/checkpoints/varibased.msgpack")
DEFAULT_BUDGETS = "8x1,8x2,8x4,16x1,64x1"
HOSTED_UNIFORM_SHARE = {a.id: a.uniform_share for a in (VariBAsEDAgent, VariBAsEDBanditAgent)}
ROOTS, REPEATS = 128, 7


class Budget(NamedTuple):
    particles: int
    depth: int

    @property
    def name(self) -> str:
        return f"{self.particles}x{self.depth}"


def parse_budgets(text: str) -> list[Budget]:
    """``"8x1,32x4"`` -> budgets (particles x depth), in the order given."""
    budgets = []
    for item in text.split(","):
        particles, sep, depth = item.strip().partition("x")
        if not sep or not particles.isdigit() or not depth.isdigit():
            raise ValueError(f"budget {item!r} is not PARTICLESxDEPTH, e.g. 8x2")
        budget = Budget(int(particles), int(depth))
        if min(budget) < 1:
            raise ValueError(f"budget {item!r} needs at least one particle and one step")
        budgets.append(budget)
    return budgets


def decision_seconds(checkpoint: Path, agent: str, budget: Budget, uniform_share: float) -> float:
    """Median seconds of one compiled planner decision for ``ROOTS`` fresh campaigns of the
    preset's first group (the planner's shapes are the same in every group)."""
    alg, params = trained(checkpoint, agent, *budget, uniform_share)
    group = alg.family.groups[0]
    hyper = jax.vmap(lambda best: alg.planning.initial(params, group, best))(jnp.zeros(ROOTS))

    @jax.jit
    def decide(params, key, hyper):
        return act(alg.planning, alg.config.smc(), params, key, hyper, greedy=True).action

    keys = jax.random.split(jax.random.key(0), REPEATS + 1)
    decide(params, keys[0], hyper).block_until_ready()  # compile
    seconds = []
    for key in keys[1:]:
        start = time.perf_counter()
        decide(params, key, hyper).block_until_ready()
        seconds.append(time.perf_counter() - start)
    return float(np.median(seconds))


def sweep(
    checkpoint: Path,
    agent: str,
    steps: int,
    default: Budget,
    budgets: list[Budget],
    tasks: int,
    seed: int,
    uniform_share: float,
    console: Console,
) -> dict[str, Any]:
    """Every budget's regrets paired against ``default``'s (``compare_cells`` entries) and
    its decision time, also relative to the default's."""

    def played(budget: Budget) -> tuple[list[CellRegret], float]:
        with console.status(f"{tasks} held-out campaigns per cell at {budget.name}"):
            cells = held_out(checkpoint, agent, *budget, tasks, seed, uniform_share)
            return cells, decision_seconds(checkpoint, agent, budget, uniform_share)

    runs = {budget: played(budget) for budget in dict.fromkeys([default, *budgets])}
    base, base_seconds = runs[default]
    rows = []
    for budget, (cells, seconds) in runs.items():  # the default first, each budget once
        report = compare_cells(agent, steps, base, cells)
        rows.append(
            {
                "budget": budget.name,
                "particles": budget.particles,
                "depth": budget.depth,
                "decision_seconds": seconds,
                "relative_cost": seconds / base_seconds,
                "roots": ROOTS,
            }
            | report
        )
    return {"default": default.name, "tasks": tasks, "seed": seed,
            "uniform_share": uniform_share, "budgets": rows}  # fmt: skip


def budget_table(report: dict[str, Any]) -> Table:
    table = Table(
        title=f"planner budgets against the default {report['default']}, mean over cells, "
        f"{report['tasks']} tasks per cell, uniform share {report['uniform_share']:g} "
        "(99% BCa; negative is better)"
    )
    for column in ("budget", f"ms / {ROOTS}", "cost", "cum. regret", "difference",
                   "final simple regret", "difference", "verdict"):  # fmt: skip
        table.add_column(column)
    for row in report["budgets"]:
        overall = row["mean_over_cells"]
        cells = []
        for measure in MEASURES:
            d = overall[measure]["difference"]
            cells += [f"{overall[measure]['after']:.4g}",
                      f"{d['mean']:+.3g} [{d['lo']:+.3g}, {d['hi']:+.3g}]"]  # fmt: skip
        cost = [f"{1e3 * row['decision_seconds']:.1f}", f"{row['relative_cost']:.2f}x"]
        table.add_row(row["budget"], *cost, *cells, overall["verdict"])
    return table


def plot_budgets(report: dict[str, Any], path: Path) -> Path:
    """The paired difference in mean cumulative regret (left) and the cost (right) per budget."""
    rows = report["budgets"]
    names = [row["budget"] for row in rows]
    differences = [row["mean_over_cells"]["cumulative_regret"]["difference"] for row in rows]
    figure, (regret, cost) = plt.subplots(1, 2, figsize=(9, 3.6))
    means = [d["mean"] for d in differences]
    errors = [[m - d["lo"] for m, d in zip(means, differences, strict=True)],
              [d["hi"] - m for m, d in zip(means, differences, strict=True)]]  # fmt: skip
    regret.errorbar(names, means, yerr=errors, fmt="o", capsize=4)
    regret.axhline(0.0, color="grey", lw=0.8)
    regret.set_xlabel("particles x depth")
    regret.set_ylabel(f"cum. regret - {report['default']}'s (99% BCa)")
    cost.bar(names, [row["relative_cost"] for row in rows])
    cost.set_xlabel("particles x depth")
    cost.set_ylabel(f"decision time / {report['default']}'s")
    figure.suptitle(f"planning budget, mean over cells, {report['tasks']} held-out tasks per cell")
    return save_figure(figure, path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, nargs="?", default=DEFAULT_CHECKPOINT)
    parser.add_argument("--budgets", default=DEFAULT_BUDGETS, help="PARTICLESxDEPTH, ...")
    parser.add_argument("--tasks", type=int, default=DEFAULT_TASKS, help="campaigns per cell")
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="held-out task seed")
    parser.add_argument("--uniform-share", type=float,
                        help="share of uniform prior atoms [the hosted agent's]")  # fmt: skip
    parser.add_argument("--json", type=Path, help="also write the report here")
    parser.add_argument("--plot", type=Path, help="also draw it here (PNG)")
    args = parser.parse_args(argv)
    if args.tasks < 2:
        parser.error("--tasks must be at least 2 for an interval")
    try:
        budgets = parse_budgets(args.budgets)
    except ValueError as error:
        parser.error(str(error))
    card = card_of(args.checkpoint)
    share = args.uniform_share
    if share is None:
        share = HOSTED_UNIFORM_SHARE.get(card["agent"], 0.0)
    if not 0.0 <= share < 1.0:
        parser.error(f"--uniform-share must lie in [0, 1), got {share}")
    default = Budget(card["planner_default"]["particles"], card["planner_default"]["depth"])
    console = Console(stderr=True)
    report = sweep(args.checkpoint, card["agent"], card["prior"]["horizon"], default, budgets,
                   args.tasks, args.seed, share, console)  # fmt: skip
    report = {"checkpoint": str(args.checkpoint), "agent": card["agent"]} | report
    Console().print(budget_table(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        console.print(f"wrote {args.json}")
    if args.plot:
        console.print(f"wrote {plot_budgets(report, args.plot)}")


if __name__ == "__main__":
    main()
