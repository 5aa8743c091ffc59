"""Paired comparison of two runs of the agents benchmark, task by task.

Two ``agents.json`` files (``benchmarks/agents.py``) that ran the same cells on the same seed
hold regrets of the same held-out tasks, so a change of checkpoint is judged by the per-task
differences (new - old), which cancel the spread between tasks that unpaired intervals carry.
For every row both files hold (agent and reward mode, prior, dims or arms, steps) it reports
the mean difference of cumulative and of final simple regret with 99% BCa intervals, and the
verdict the cumulative-regret interval gives: ``better`` (below 0), ``worse`` (above 0) or ``tie``.
Rows whose seed or task count differ are not paired and are refused.

    git show HEAD:benchmarks/results/agents.json > /tmp/before.json
    python -m benchmarks.compare /tmp/before.json benchmarks/results/agents.json \\
        [--agents varibased] [--json /tmp/compare.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from benchmarks.stats import mean_summary

MEASURES = ("cumulative_regret", "final_simple_regret")
KEY_FIELDS = ("agent", "prior", "dims", "arms", "steps")  # what makes two rows one cell


def _row_key(row: dict[str, Any]) -> tuple:
    return tuple(row.get(field) for field in KEY_FIELDS)


def _cell(entry: dict[str, Any]) -> str:
    sizes = [f"{name}={entry[field]}" for name, field in (("k", "arms"), ("D", "dims"))
             if entry[field] is not None]  # fmt: skip
    return " ".join([entry["prior"], *sizes, f"T={entry['steps']}"])


def compare(before: dict[str, Any], after: dict[str, Any], agents: tuple[str, ...] = ()) -> list:
    """One entry per row the two reports share (restricted to agent ids starting with one of
    ``agents`` when given): the paired mean differences and the verdict."""
    earlier = {_row_key(row): row for row in before["results"]}
    entries = []
    for row in after["results"]:
        key = _row_key(row)
        old = earlier.get(key)
        if old is None or (agents and not row["agent"].startswith(agents)):
            continue
        if (old["seed"], old["tasks"]) != (row["seed"], row["tasks"]):
            raise ValueError(
                f"{key}: seed/tasks {old['seed']}/{old['tasks']} against "
                f"{row['seed']}/{row['tasks']}, so the tasks are not the same"
            )
        cell = dict(zip(KEY_FIELDS, key, strict=True))
        entries.append(paired_entry(cell, old["per_task"], row["per_task"]))
    return entries


def paired_entry(cell: dict[str, Any], before: dict, after: dict) -> dict[str, Any]:
    """``cell`` with, per measure, both means, the paired mean difference (after - before) and
    the verdict of its cumulative-regret interval; ``before``/``after`` map each of
    ``MEASURES`` to the per-task values of the same tasks."""
    entry = dict(cell)
    for measure in MEASURES:
        new, base = (np.asarray(values[measure], float) for values in (after, before))
        entry[measure] = {"before": float(base.mean()), "after": float(new.mean())}
        entry[measure]["difference"] = mean_summary(new - base)
    entry["verdict"] = verdict(entry["cumulative_regret"]["difference"])
    return entry


def verdict(difference: dict[str, float]) -> str:
    """``better`` (interval below 0), ``worse`` (above 0) or ``tie``."""
    return "better" if difference["hi"] < 0 else "worse" if difference["lo"] > 0 else "tie"


def comparison_table(entries: list) -> Table:
    table = Table(title="after - before, the same tasks (mean, 99% BCa); negative is better")
    for column in ("agent", "cell", "cum. regret", "difference", "final simple regret", "diff.",
                   "verdict"):  # fmt: skip
        table.add_column(column)
    for e in entries:
        cells = []
        for measure in MEASURES:
            m = e[measure]
            d = m["difference"]
            cells += [
                f"{m['before']:.4g} -> {m['after']:.4g}",
                f"{d['mean']:+.3g} [{d['lo']:+.3g}, {d['hi']:+.3g}]",
            ]
        table.add_row(escape(e["agent"]), _cell(e), *cells, e["verdict"])
    return table


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path, help="agents.json of the baseline run")
    parser.add_argument("after", type=Path, help="agents.json of the run to judge")
    parser.add_argument("--agents", nargs="*", default=(), help="agent id prefixes to keep")
    parser.add_argument("--json", type=Path, help="also write the comparison here")
    args = parser.parse_args(argv)
    before, after = (json.loads(path.read_text()) for path in (args.before, args.after))
    entries = compare(before, after, tuple(args.agents))
    if not entries:
        raise SystemExit("the two reports share no rows")
    Console().print(comparison_table(entries))
    if args.json:
        args.json.write_text(json.dumps(entries, indent=2) + "\n")
        Console().print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
