"""PNG plots of a benchmark report (simple-regret curves with 99% bands, latency bars) and
of a trained agent's learning curve (held-out metrics against env steps and wall-clock)."""

from __future__ import annotations

import ast
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402

DPI = 80  # small files: results are committed
REGRET_FLOOR = 1e-5  # a log axis cannot show 0; smaller regrets are drawn at the floor
# Learning-curve keys measured on held-out tasks (rl2 records simple regret, the VariBAsED
# trainer the mean cumulative regret on the iterations it evaluates); training losses are not.
HELD_OUT_METRICS = (
    "simple_regret@5",
    "simple_regret@10",
    "simple_regret@20",
    "held_out_cumulative_regret",
)

Row = dict[str, Any]


def save_figure(figure, path: Path) -> Path:
    """Lay out, write as a small PNG (parents made) and free the figure."""
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    plt.close(figure)
    return path


def _label(rows: Sequence[Row]) -> str:
    first = rows[0]
    size = f"K={first['arms']}" if first.get("arms") else f"D={first['dims']}"
    return f"{first['prior']} {size} T={first['steps']}, {first['tasks']} tasks"


def stem(row: Row) -> str:
    """File-name stem of the cell a result row belongs to."""
    size = f"k{row['arms']}" if row.get("arms") else f"d{row['dims']}"
    return f"{row['prior']}_{size}_t{row['steps']}"


def plot_simple_regret(rows: Sequence[Row], path: Path) -> Path:
    """Median simple regret per step with its 99% BCa band, one line per agent."""
    figure, axes = plt.subplots(figsize=(6.4, 4.2))
    for row in rows:
        curve = row["simple_regret_curve"]
        steps = range(1, len(curve) + 1)
        floor = lambda key, curve=curve: [max(c[key], REGRET_FLOOR) for c in curve]
        (line,) = axes.plot(steps, floor("median"), label=row["agent"])
        axes.fill_between(steps, floor("lo"), floor("hi"), color=line.get_color(), alpha=0.2)
    axes.set_yscale("log")
    axes.set_xlabel("experiments")
    axes.set_ylabel("simple regret (median, 99% BCa band)")
    axes.set_title(_label(rows))
    axes.legend()
    return save_figure(figure, path)


def plot_latency(rows: Sequence[Row], path: Path) -> Path:
    """Median seconds per proposal, one bar per agent (log scale)."""
    figure, axes = plt.subplots(figsize=(6.4, 3.6))
    agents = [row["agent"] for row in rows]
    seconds = [row["seconds_per_proposal"]["median"] for row in rows]
    bars = axes.bar(agents, seconds, color="tab:blue")
    axes.bar_label(bars, labels=[f"{s:.3g} s" for s in seconds])
    axes.set_yscale("log")
    axes.set_ylabel("seconds per proposal (median)")
    axes.set_title(_label(rows))
    return save_figure(figure, path)


def write_plots(rows: Sequence[Row], directory: Path) -> list[Path]:
    """Both plots of one report into ``directory``; returns the files written."""
    if not rows:
        return []
    directory.mkdir(parents=True, exist_ok=True)
    name = stem(rows[0])
    return [
        plot_simple_regret(rows, directory / f"simple_regret_{name}.png"),
        plot_latency(rows, directory / f"latency_{name}.png"),
    ]


def held_out_points(entries: Sequence[dict | str]) -> list[dict[str, float]]:
    """The learning-curve entries of a model card that carry a held-out metric, as
    ``{"env_steps", "wall_s", <metric>: value}``. Cards may store an entry as the string of a
    Python dict; it is parsed as a literal, never evaluated."""
    points = []
    for entry in entries:
        record = ast.literal_eval(entry) if isinstance(entry, str) else entry
        metrics = {k: float(record[k]) for k in HELD_OUT_METRICS if record.get(k) is not None}
        if metrics:
            points.append(
                {"env_steps": float(record["env_steps"]), "wall_s": float(record["wall_s"])}
                | metrics
            )
    return points


def plot_learning_curve(agent: str, points: Sequence[dict[str, float]], path: Path) -> Path:
    """Every held-out metric of ``points`` against env steps (left) and wall-clock (right)."""
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for metric in HELD_OUT_METRICS:
        measured = [p for p in points if metric in p]
        if not measured:
            continue
        for ax, x in zip(axes, ("env_steps", "wall_s"), strict=True):
            ax.plot([p[x] for p in measured], [p[metric] for p in measured], "o-", label=metric)
    axes[0].set_xlabel("environment steps")
    axes[1].set_xlabel("wall-clock seconds of training")
    axes[0].set_ylabel("held-out regret")
    axes[0].legend()
    figure.suptitle(f"{agent}: learning curve on held-out tasks")
    return save_figure(figure, path)
