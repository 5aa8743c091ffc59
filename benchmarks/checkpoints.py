"""Paired comparison of two checkpoints of one trained agent on the training's held-out tasks.

For choosing between training runs (a cooldown against the checkpoint it started from, one
setting against another) without using the benchmark's seed, which is kept for the figures
we report. Both checkpoints play the same ``--tasks`` campaigns in every cell (group and
reward mode) of the ``basil train`` held-out seed, acting as ``basil train``'s own
evaluation does: the training preset of the agent the cards name, the ``before`` card's
planner budget unless ``--particles``/``--depth`` are given, outside the hosted data frame.
``basil train`` evaluates 32 tasks per cell, too few to select by. Here each cell's paired
difference (after - before) gets a 99% BCa interval, and so does the mean over the cells,
the measure ``basil train`` selects by.

    python -m benchmarks.checkpoints agents/checkpoints/varibased.msgpack \\
        /tmp/run/varibased.msgpack [--tasks 128] [--json /tmp/checkpoints.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from agents.networks.model import params_from_bytes
from agents.training.belief_model import BeliefPlanning
from agents.training.train import HELD_OUT_SEED, CellRegret, held_out_cells, preset
from agents.training.varibased import VariBAsED
from benchmarks.compare import MEASURES, comparison_table, paired_entry

DEFAULT_TASKS = 128


def card_of(checkpoint: Path) -> dict[str, Any]:
    card = Path(checkpoint).with_suffix(".json")
    if not card.exists():
        raise SystemExit(f"{checkpoint} has no model card beside it ({card.name})")
    return json.loads(card.read_text())


def trained(
    checkpoint: Path, agent: str, particles: int, depth: int, uniform_share: float = 0.0
) -> tuple[VariBAsED, Any]:
    """The checkpoint's network in ``agent``'s training preset at this planner budget, and
    its parameters; ``uniform_share`` of the planner's prior atoms uniform (the training
    plans with none, the hosted agents with their own ``uniform_share``)."""
    net_config, params = params_from_bytes(Path(checkpoint).read_bytes())
    family, config, _ = preset(agent, particles, depth)
    alg = VariBAsED(net_config, family, config)
    alg.planning = BeliefPlanning(alg.net, family, uniform_share)
    return alg, params


def held_out(
    checkpoint: Path,
    agent: str,
    particles: int,
    depth: int,
    tasks: int,
    seed: int,
    uniform_share: float = 0.0,
) -> list[CellRegret]:
    """The checkpoint's per-task regrets in every cell of ``agent``'s training preset."""
    alg, params = trained(checkpoint, agent, particles, depth, uniform_share)
    return held_out_cells(alg, params, tasks, seed)


def _per_task(cells: list[CellRegret]) -> dict[str, np.ndarray]:
    """Each measure averaged over the cells, task by task (cell i's task j is key j)."""
    return {m: np.mean([getattr(c, m) for c in cells], axis=0) for m in MEASURES}


def compare_cells(
    agent: str, steps: int, before: list[CellRegret], after: list[CellRegret]
) -> dict[str, Any]:
    """Paired entries (``benchmarks.compare.paired_entry``) per cell and over all cells."""
    entries = []
    for old, new in zip(before, after, strict=True):
        size = "arms" if old.group.prior == "bandit" else "dims"
        cell = {"agent": f"{agent}[{old.mode}]", "prior": old.group.prior, "dims": None,
                "arms": None, "steps": steps} | {size: old.group.size}  # fmt: skip
        entries.append(paired_entry(cell, _per_task([old]), _per_task([new])))
    overall = {"agent": agent, "prior": "all cells", "dims": None, "arms": None, "steps": steps}
    return {"cells": entries, "mean_over_cells": paired_entry(overall, _per_task(before),
                                                              _per_task(after))}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path, help="the baseline checkpoint (.msgpack)")
    parser.add_argument("after", type=Path, help="the checkpoint to judge")
    parser.add_argument("--tasks", type=int, default=DEFAULT_TASKS, help="campaigns per cell")
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="held-out task seed")
    parser.add_argument("--particles", type=int, help="planner particles [the before card's]")
    parser.add_argument("--depth", type=int, help="planner depth [the before card's]")
    parser.add_argument("--json", type=Path, help="also write the comparison here")
    args = parser.parse_args(argv)
    if args.tasks < 2:
        parser.error("--tasks must be at least 2 for an interval")
    cards = [card_of(path) for path in (args.before, args.after)]
    agent = cards[0]["agent"]
    if cards[1]["agent"] != agent:
        raise SystemExit(f"the checkpoints are of {agent} and {cards[1]['agent']}")
    budget = cards[0]["planner_default"]
    particles, depth = args.particles or budget["particles"], args.depth or budget["depth"]
    console = Console(stderr=True)
    regrets = []
    for path in (args.before, args.after):
        with console.status(f"{args.tasks} held-out campaigns per cell with {path}"):
            regrets.append(held_out(path, agent, particles, depth, args.tasks, args.seed))
    steps = cards[0]["prior"]["horizon"]
    report = compare_cells(agent, steps, *regrets)
    Console().print(comparison_table([*report["cells"], report["mean_over_cells"]]))
    if args.json:
        report |= {"before": str(args.before), "after": str(args.after), "tasks": args.tasks,
                   "seed": args.seed, "particles": particles, "depth": depth}  # fmt: skip
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
