"""PNG plots of a benchmark report: simple-regret curves with 99% bands, latency bars."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402

REGRET_FLOOR = 1e-5  # a log axis cannot show 0; smaller regrets are drawn at the floor

Row = dict[str, Any]


def _label(rows: Sequence[Row]) -> str:
    first = rows[0]
    size = f"K={first['arms']}" if first.get("arms") else f"D={first['dims']}"
    return f"{first['prior']} {size} T={first['steps']}, {first['tasks']} tasks"


def _stem(rows: Sequence[Row]) -> str:
    first = rows[0]
    size = f"k{first['arms']}" if first.get("arms") else f"d{first['dims']}"
    return f"{first['prior']}_{size}_t{first['steps']}"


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
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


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
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_plots(rows: Sequence[Row], directory: Path) -> list[Path]:
    """Both plots of one report into ``directory``; returns the files written."""
    if not rows:
        return []
    directory.mkdir(parents=True, exist_ok=True)
    stem = _stem(rows)
    return [
        plot_simple_regret(rows, directory / f"simple_regret_{stem}.png"),
        plot_latency(rows, directory / f"latency_{stem}.png"),
    ]
