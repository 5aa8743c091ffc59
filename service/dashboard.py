"""What the dashboard shows, computed on the server: the numbers from the campaign
repository, the plots as inline SVG drawn with matplotlib's object API (a ``Figure`` per plot,
no pyplot state, so safe in request threads; no JavaScript and no network at run time)."""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from agents.space import DesignSpace
from service import campaigns, executor
from service.db import Database
from service.schemas import MAX_LIMIT
from service.security import Principal

SLICE_POINTS = 41  # grid of a continuous parameter's 1-D slice
_BLUE, _ORANGE, _GREY = "#1f77b4", "#ff7f0e", "#888888"


def svg(figure: Figure) -> str:
    """The figure as an ``<svg>`` element to inline in HTML (no XML prolog)."""
    buffer = io.StringIO()
    figure.savefig(buffer, format="svg", bbox_inches="tight")
    text = buffer.getvalue()
    return text[text.index("<svg") :]


def _figure(width: float = 6.4, height: float = 3.2) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


def best_so_far(values: np.ndarray, goal: str) -> np.ndarray:
    return np.maximum.accumulate(values) if goal == "maximize" else np.minimum.accumulate(values)


def progress_plot(history: list[dict[str, Any]], objective: dict[str, Any]) -> str:
    """Observed values and the best so far against the experiment index (arrival order)."""
    done = [h for h in history if not h["failed"]]
    figure = _figure()
    axes = figure.subplots()
    if done:
        index = np.arange(1, len(done) + 1)
        values = np.array([h["value"] for h in done], dtype=float)
        axes.plot(index, values, "o", color=_BLUE, label="observed")
        axes.step(
            index,
            best_so_far(values, objective["goal"]),
            where="post",
            color=_ORANGE,
            label="best so far",
        )
        axes.legend(loc="best")
    else:
        axes.text(0.5, 0.5, "no results yet", ha="center", va="center", transform=axes.transAxes)
    axes.set_xlabel("experiment (arrival order)")
    axes.set_ylabel(objective["name"])
    axes.set_title(f"{objective['name']} ({objective['goal']})")
    return svg(figure)


def diagnostics_plot(history: list[dict[str, Any]]) -> str:
    """The belief's entropy and OOD score after each logged observation."""
    figure = _figure(height=3.6)
    entropy_axes, ood_axes = figure.subplots(2, 1, sharex=True)
    seq = [h["seq"] for h in history]
    entropy_axes.plot(
        seq, [h["belief"]["entropy"] for h in history], "-o", color=_BLUE, markersize=3
    )
    entropy_axes.set_ylabel("entropy (nats)")
    ood_axes.plot(
        seq, [h["belief"]["ood_score"] for h in history], "-o", color=_ORANGE, markersize=3
    )
    ood_axes.set_ylabel("OOD score")
    ood_axes.set_xlabel("observation")
    entropy_axes.set_title("belief diagnostics")
    return svg(figure)


@dataclass(frozen=True)
class Slice:
    name: str
    labels: list[Any]  # the parameter's values along the slice, in its own units
    frames: np.ndarray  # [S, frame_dim]
    categorical: bool


def slices(space: DesignSpace, through: dict[str, Any]) -> list[Slice]:
    """1-D slices through the point ``through``: one parameter varies over its range, the
    others stay where they are."""
    base = space.encode(through)
    out = []
    for parameter, block in space.blocks:
        if parameter.type == "categorical":
            frames = np.repeat(base[None], parameter.width, axis=0)
            frames[:, block] = np.eye(parameter.width)
        else:
            frames = np.repeat(base[None], SLICE_POINTS, axis=0)
            frames[:, block] = np.linspace(0.0, 1.0, SLICE_POINTS)[:, None]
            frames = np.unique(space.project(frames), axis=0)  # integers: one per grid point
            frames = frames[np.argsort(frames[:, block.start])]
        labels = [space.decode(f)[parameter.name] for f in frames]
        out.append(Slice(parameter.name, labels, frames, parameter.type == "categorical"))
    return out


def predictive_plot(setup: campaigns.Setup, belief, through: dict[str, Any]) -> str:
    """Predictive mean +/- one std along each parameter, through ``through``."""
    cuts = slices(setup.space, through)
    # One summarize call of a fixed size (each slice padded to the longest): a jitted
    # agent compiles once per campaign, not once per slice length.
    points = max(SLICE_POINTS, *(len(c.frames) for c in cuts))
    padded = np.concatenate(
        [np.pad(c.frames, ((0, points - len(c.frames)), (0, 0)), mode="edge") for c in cuts]
    )
    summary = executor.run(setup.agent.summarize, setup.space, belief, padded)
    means = np.asarray(summary.mean, dtype=float).reshape(len(cuts), points)
    stds = np.asarray(summary.std, dtype=float).reshape(len(cuts), points)
    columns, rows = min(len(cuts), 3), -(-len(cuts) // 3)
    figure = _figure(width=3.2 * columns, height=2.8 * rows)
    grid = figure.subplots(rows, columns, squeeze=False).ravel()
    for axes, cut, mean, std in zip(grid, cuts, means, stds, strict=False):
        mean = np.array([setup.objective.from_frame(m) for m in mean[: len(cut.labels)]])
        std = std[: len(cut.labels)]
        x = np.arange(len(cut.labels)) if cut.categorical else np.array(cut.labels, float)
        if cut.categorical:
            axes.errorbar(x, mean, yerr=std, fmt="o", color=_BLUE, capsize=3)
            axes.set_xticks(x, [str(label) for label in cut.labels], rotation=30)
        else:
            axes.plot(x, mean, color=_BLUE)
            axes.fill_between(x, mean - std, mean + std, color=_BLUE, alpha=0.25)
            axes.axvline(float(through[cut.name]), color=_GREY, linestyle="--", linewidth=1)
        axes.set_xlabel(cut.name)
    grid[0].set_ylabel(f"{setup.objective.name}: mean +/- std")
    for axes in grid[len(cuts) :]:
        axes.set_visible(False)
    return svg(figure)


def centre(space: DesignSpace) -> dict[str, Any]:
    return space.decode(space.project(np.full(space.frame_dim, 0.5)))


def campaign_page(db: Database, principal: Principal, campaign_id: str) -> dict[str, Any]:
    """Everything the campaign page renders; 404 for a campaign the key may not see."""
    campaign = campaigns.get_campaign(db, principal, campaign_id)
    history = campaigns.history(db, principal, campaign_id, MAX_LIMIT, None)["observations"]
    pending = campaigns.list_experiments(db, principal, campaign_id, "pending", MAX_LIMIT, None)
    with db.read() as session:
        row = campaigns.visible(session, principal, campaign_id)
        setup = campaigns.setup_of(row)
        belief, _, _ = campaigns.load_belief(session, row, setup)
    through = campaign["best"]["parameters"] if campaign["best"] else centre(setup.space)
    return {
        "campaign": campaign,
        "pending": pending["experiments"],
        "through": through,
        "observations": len(history),
        "progress_svg": progress_plot(history, campaign["objective"]),
        "diagnostics_svg": diagnostics_plot(history),
        "predictive_svg": predictive_plot(setup, belief, through),
    }
