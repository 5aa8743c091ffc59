"""Per-call latency of an agent's ``update``, ``propose`` and ``summarize`` (issue target:
belief update per observation <= 1 ms).

Each agent runs 2-D box campaigns of 20 observations through its public interface, as the
service calls it: ``propose`` one experiment (no pending ones), observe a smooth test
function there, ``update``, then ``summarize`` at one query point (what the service's
diagnostics ask for). A first campaign warms up (jit compilation); the medians (and 90th
percentiles) are over the next ``--repeats`` calls of each method, wall clock, after
``jax.block_until_ready`` of the result. ``rl2`` runs with the shipped checkpoint in both
Laplace variants of ``benchmarks/laplace.py``; ``gp-ei`` runs in the same process as a
reference, since timings on a shared machine compare only within one run.

Snapshots: the service stores a belief after every observation and reads it for every
proposal; writing and reading each agent's last belief is timed in the snapshot format
(``agents.base.dumps_belief``) against npz, the format snapshots had before, in the same
run.

    python -m benchmarks.belief_update [--repeats 60] [--agents rl2 rl2-stationary varibased gp-ei]
        [--json benchmarks/results/belief_update.json]
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from rich.console import Console
from rich.table import Table

from agents.base import Agent, Belief, PlanningBudget, dumps_belief, loads_belief
from agents.baselines.gp_agents import GPExpectedImprovement
from agents.space import DesignSpace
from agents.trained.rl2 import RL2Agent
from agents.trained.varibased import VariBAsEDAgent

HORIZON = 20  # observations per campaign, the rl2 checkpoint's horizon
SEED = 40_000
METHODS = ("update", "propose", "summarize")
AGENTS: dict[str, Callable[[], Agent]] = {
    "rl2": RL2Agent,  # Markov "sum Sigma", window 1 (the hosted default)
    "rl2-stationary": lambda: RL2Agent(laplace_variant="stationary", laplace_window=10),
    "varibased": VariBAsEDAgent,
    "gp-ei": GPExpectedImprovement,
}


def box(dims: int = 2) -> DesignSpace:
    return DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(dims)]
    )


def objective(x: np.ndarray) -> float:
    """A smooth bump at (0.3, 0.7) with a ripple, in the agent frame."""
    return float(np.exp(-8.0 * np.sum((x - np.array([0.3, 0.7])) ** 2)) + 0.1 * np.sin(9 * x[0]))


def _timed(seconds: list[float], method: Callable, *args):
    started = time.perf_counter()
    result = jax.block_until_ready(method(*args))
    seconds.append(time.perf_counter() - started)
    return result


def _median_us(fn: Callable[[], object], repeats: int) -> float:
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - started)
    return round(1e6 * float(np.median(seconds)), 1)


def _npz(belief: Belief) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **belief)
    return buffer.getvalue()


def snapshot_costs(belief: Belief, repeats: int) -> dict[str, float]:
    """Median microseconds to write and read ``belief``, in the snapshot format and npz."""
    blob, npz = dumps_belief(belief), _npz(belief)
    costs = {
        "write_us": _median_us(lambda: dumps_belief(belief), repeats),
        "read_us": _median_us(lambda: loads_belief(blob), repeats),
        "write_npz_us": _median_us(lambda: _npz(belief), repeats),
        "read_npz_us": _median_us(lambda: loads_belief(npz), repeats),
        "bytes": len(blob),
        "bytes_npz": len(npz),
    }
    costs["read_speedup"] = round(costs["read_npz_us"] / costs["read_us"], 2)
    costs["write_speedup"] = round(costs["write_npz_us"] / costs["write_us"], 2)
    return costs


def measure(agent: Agent, repeats: int, seed: int = SEED) -> dict[str, dict[str, float]]:
    """Campaigns until every method has ``repeats`` timed calls after one warm-up campaign."""
    space = box()
    query = np.full((1, space.frame_dim), 0.5)
    budget, pending = PlanningBudget(), np.zeros((0, space.frame_dim))
    times: dict[str, list[float]] = {m: [] for m in METHODS}
    campaign = 0
    while min(len(t) for t in times.values()) < repeats + HORIZON:
        belief = agent.init_belief(space, seed + campaign)
        for key in jax.random.split(jax.random.key(seed + campaign), HORIZON):
            proposal = _timed(
                times["propose"], agent.propose, space, belief, pending, 1, budget, key
            )
            x = proposal.points[0]
            belief = _timed(times["update"], agent.update, space, belief, x, objective(x))
            _timed(times["summarize"], agent.summarize, space, belief, query)
        campaign += 1
    return {
        "snapshot": snapshot_costs(belief, 10 * repeats),
    } | {
        method: {
            "median_ms": round(1e3 * float(np.median(t[HORIZON:])), 4),
            "p90_ms": round(1e3 * float(np.percentile(t[HORIZON:], 90)), 4),
            "calls": len(t) - HORIZON,
        }
        for method, t in times.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=60, help="timed calls per method")
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/belief_update.json"))
    args = parser.parse_args()
    results = {
        "repeats": args.repeats,
        "horizon": HORIZON,
        "seed": SEED,
        "machine": f"{platform.platform()}, jax {jax.__version__}, {jax.devices()[0]}",
        "agents": {name: measure(AGENTS[name](), args.repeats) for name in args.agents},
    }
    table = Table(title=f"per-call latency, 2-D box, median (p90) over {args.repeats} calls, ms")
    table.add_column("agent")
    for method in METHODS:
        table.add_column(method, justify="right")
    for name, row in results["agents"].items():
        table.add_row(
            name, *(f"{row[m]['median_ms']:.3f} ({row[m]['p90_ms']:.3f})" for m in METHODS)
        )
    Console().print(table)
    snapshots = Table(title="belief snapshot, median us: this format against npz (earlier)")
    for column in ("agent", "write", "write npz", "read", "read npz", "read speed-up", "bytes"):
        snapshots.add_column(column, justify="right")
    for name, row in results["agents"].items():
        cost = row["snapshot"]
        snapshots.add_row(
            name,
            *(f"{cost[k]:.0f}" for k in ("write_us", "write_npz_us", "read_us", "read_npz_us")),
            f"{cost['read_speedup']:.1f}x",
            f"{cost['bytes']} ({cost['bytes_npz']})",
        )
    Console().print(snapshots)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    Console().print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
