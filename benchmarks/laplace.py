"""Laplace diagnostics of the ``rl2`` agent (source Fig. 2.2 analogue).

For held-out ``fourier`` campaigns (D = 1..4, the agent's own policy acting) the post-hoc
Laplace belief's differential entropy and consecutive KL(b_t || b_{t-1}) are traced over the
20 observations, for the Markov "sum Sigma" variant (window 1) and the stationary variant
(window 10), beside the learned VRNN belief head of the same network (the baseline the
source compares against). Lines are means with 99% BCa intervals over campaigns. The
Laplace KL is also tried as an OOD signal: its AUROC separating in-prior campaigns from a
rougher GP prior's (``benchmarks.ood`` evaluates the agents' own OOD score).

    python -m benchmarks.laplace [--campaigns 32] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
from rich.console import Console
from rich.table import Table

from agents.trained.rl2 import CHECKPOINT, RL2Agent, trace_campaigns
from agents.training.rl2 import held_out_campaigns
from benchmarks.ood import rough_gp_family
from benchmarks.plots import plt, save_figure
from benchmarks.stats import auroc, bootstrap_interval

VARIANTS = {"markov (sum Sigma, k=1)": ("markov", 1), "stationary (k=10)": ("stationary", 10)}


def series(values: np.ndarray) -> dict[str, list[float]]:
    """Mean and 99% BCa interval per step of ``values`` [B, T]."""
    intervals = [
        bootstrap_interval(values[:, t], np.mean, resamples=2000) for t in range(values.shape[1])
    ]
    return {k: [round(getattr(i, k), 5) for i in intervals] for k in ("estimate", "lo", "hi")}


def run(campaigns: int, out: Path, seed: int = 30_000) -> dict:
    started = time.monotonic()
    results: dict = {"campaigns_per_group": campaigns, "seed": seed, "variants": {}}
    agents = {
        name: RL2Agent(CHECKPOINT, laplace_variant=v, laplace_window=k)
        for name, (v, k) in VARIANTS.items()
    }
    family = next(iter(agents.values())).family
    held_out = held_out_campaigns(family, seed, campaigns)
    rough = rough_gp_family(family)
    rough_held_out = held_out_campaigns(rough, seed + 1, campaigns)
    fourier_rows = np.concatenate(
        [
            np.arange(i * campaigns, (i + 1) * campaigns)
            for i, g in enumerate(family.groups)
            if g.prior == "fourier"
        ]
    )
    traces, ood_traces = {}, {}
    for name, agent in agents.items():
        trace = jax.jit(trace_campaigns, static_argnums=(0, 1))
        traces[name] = jax.device_get(
            trace(agent, family, held_out.campaigns, held_out.optimum, jax.random.key(seed))
        )
        ood_traces[name] = jax.device_get(
            trace(
                agent,
                rough,
                rough_held_out.campaigns,
                rough_held_out.optimum,
                jax.random.key(seed + 1),
            )
        )
        window = agent.ood_window
        in_kl = np.asarray(traces[name].consecutive_kl)[:, -window:].mean(axis=1)
        out_kl = np.asarray(ood_traces[name].consecutive_kl)[:, -window:].mean(axis=1)
        t = traces[name]
        results["variants"][name] = {
            "entropy": series(np.asarray(t.entropy)[fourier_rows]),
            "consecutive_kl": series(np.asarray(t.consecutive_kl)[fourier_rows]),
            "auroc_laplace_kl": auroc(in_kl, out_kl),
        }
    first = traces[next(iter(traces))]
    results["vrnn_baseline"] = {
        "entropy": series(np.asarray(first.vrnn_entropy)[fourier_rows]),
        "consecutive_kl": series(np.asarray(first.vrnn_kl)[fourier_rows]),
    }
    results["simple_regret_fourier"] = series(np.asarray(first.simple_regret)[fourier_rows])
    results["wall_s"] = round(time.monotonic() - started, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "laplace.json").write_text(json.dumps(results, indent=2) + "\n")
    plot(results, out / "laplace.png")
    return results


def plot(results: dict, path: Path) -> None:
    lines = {**results["variants"], "VRNN head (learned)": results["vrnn_baseline"]}
    fig, axes = plt.subplots(2, 1, figsize=(6, 6), sharex=True)
    for ax, metric, label in zip(
        axes, ("consecutive_kl", "entropy"), ("KL(q_t || q_{t-1})", "entropy (nats)"), strict=True
    ):
        for name, data in lines.items():
            s = data[metric]
            steps = np.arange(1, len(s["estimate"]) + 1)
            ax.plot(steps, s["estimate"], label=name)
            ax.fill_between(steps, s["lo"], s["hi"], alpha=0.25)
        ax.set_ylabel(label)
    axes[0].set_yscale("symlog", linthresh=1e-2)
    axes[1].set_xlabel("observations t")
    axes[0].legend(fontsize=8)
    fig.suptitle("rl2 belief diagnostics on held-out fourier campaigns (99% BCa)")
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--campaigns", type=int, default=32, help="held-out campaigns per group")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    results = run(args.campaigns, args.out)
    table = Table(title="rl2 Laplace diagnostics (fourier, mean over campaigns)")
    for column in ("belief", "entropy t=1", "entropy t=T", "ratio T/1", "KL t=2", "KL t=T",
                   "AUROC KL"):  # fmt: skip
        table.add_column(column)
    lines = {**results["variants"], "VRNN head (learned)": results["vrnn_baseline"]}
    for name, data in lines.items():
        entropy, kl = data["entropy"]["estimate"], data["consecutive_kl"]["estimate"]
        table.add_row(
            name, f"{entropy[0]:.2f}", f"{entropy[-1]:.2f}",
            f"{np.exp(entropy[-1] - entropy[0]):.2e} (volume)", f"{kl[1]:.3f}", f"{kl[-1]:.3f}",
            f"{data.get('auroc_laplace_kl', float('nan')):.3f}",
        )  # fmt: skip
    Console().print(table)
    Console().print(f"wrote {args.out / 'laplace.json'} and {args.out / 'laplace.png'}")


if __name__ == "__main__":
    main()
