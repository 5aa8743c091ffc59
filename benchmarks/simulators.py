"""Environment steps per second of every prior, for 1, 64 and 4096 vmapped environments.

Each measurement jits one ``lax.scan`` of ``steps`` environment steps (uniform random
actions) vmapped over a batch of tasks, runs it once to compile, then reports the median
wall time of ``repeats`` runs. The baseline of each prior is its own single environment:
the ``x 1 env`` column is the throughput ratio that vmapping buys.

    python benchmarks/simulators.py [--quick] --json PATH
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: this file would shadow the package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

import simulators  # noqa: E402

BATCHES = (1, 64, 4096)


def action_sampler(prior: Any) -> Callable[[jax.Array], jax.Array]:
    """Uniform random actions: an index for discrete priors, a point of [0, 1]^D otherwise."""
    if hasattr(prior, "num_actions"):
        return lambda key: jax.random.randint(key, (), 0, prior.num_actions)
    return lambda key: jax.random.uniform(key, (prior.dims,))


def make_rollout(prior: Any, steps: int) -> Callable[..., jax.Array]:
    """Jitted (tasks, states, key) -> summed reward of a scan of ``steps`` over the batch."""
    sample_action = action_sampler(prior)

    def one(task, state, key):
        def body(state, key):
            k_action, k_step = jax.random.split(key)
            state, timestep = prior.step(k_step, state, sample_action(k_action), task)
            return state, timestep.reward

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1].sum()

    def batched(tasks, states, key):
        keys = jax.random.split(key, jax.tree.leaves(states)[0].shape[0])
        return jax.vmap(one)(tasks, states, keys).sum()

    return jax.jit(batched)


def measure(prior: Any, batch: int, steps: int, repeats: int) -> float:
    """Median steps per second of ``batch`` environments."""
    keys = jax.random.split(jax.random.key(0), batch)
    tasks = jax.jit(jax.vmap(prior.sample_task))(keys)
    states, _ = jax.jit(jax.vmap(prior.reset))(keys, tasks)
    rollout = make_rollout(prior, steps)
    rollout(tasks, states, jax.random.key(1)).block_until_ready()  # compile and warm up
    times = []
    for repeat in range(repeats):
        start = time.perf_counter()
        rollout(tasks, states, jax.random.key(2 + repeat)).block_until_ready()
        times.append(time.perf_counter() - start)
    return batch * steps / statistics.median(times)


def benchmark_priors() -> dict[str, Any]:
    return {
        "fourier (D=2)": simulators.make("fourier", dims=2),
        "fourier (D=6)": simulators.make("fourier", dims=6),
        "gp rbf (D=2, M=256)": simulators.make("gp", dims=2),
        "bandit (k=5)": simulators.make("bandit"),
        "gridworld (5x5)": simulators.make("gridworld"),
        "pool fourier (N=256)": simulators.make("pool", base="fourier", size=256),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats")
    parser.add_argument("--json", type=Path, required=True, help="where to write the results")
    args = parser.parse_args()
    steps, repeats = (20, 3) if args.quick else (100, 7)

    results = []
    for name, prior in benchmark_priors().items():
        rates = {batch: measure(prior, batch, steps, repeats) for batch in BATCHES}
        results.append({"prior": name, "steps_per_second": {str(b): r for b, r in rates.items()}})

    table = Table(title=f"simulator steps/s ({jax.devices()[0].platform}, scan of {steps})")
    table.add_column("prior")
    for batch in BATCHES:
        table.add_column(f"{batch} env", justify="right")
    table.add_column(f"{BATCHES[-1]} env x 1 env", justify="right")
    for row in results:
        rates = [row["steps_per_second"][str(b)] for b in BATCHES]
        ratio = rates[-1] / rates[0]
        table.add_row(row["prior"], *(f"{r:,.0f}" for r in rates), f"{ratio:,.0f}x")
    Console().print(table)

    args.json.write_text(
        json.dumps(
            {
                "device": str(jax.devices()[0]),
                "machine": platform.machine(),
                "jax": jax.__version__,
                "steps": steps,
                "repeats": repeats,
                "dtype": str(jnp.zeros(()).dtype),
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
