"""Laplace diagnostics of the ``rl2`` agent (source Fig. 2.2 analogue) and its OOD signal.

For held-out ``fourier`` campaigns (D = 1..4, the agent's own policy acting) the post-hoc
Laplace belief's differential entropy and consecutive KL(b_t || b_{t-1}) are traced over the
20 observations, for the Markov "sum Sigma" variant (window 1) and the stationary variant
(window 10), beside the learned VRNN belief head of the same network (the baseline the
source compares against). Lines are means with 99% BCa intervals over campaigns.

OOD: in-prior campaigns (the training groups) against campaigns of a rougher GP prior
(length-scales 0.02-0.05 instead of 0.1-0.5); AUROC at the last step of the agent's OOD
score (windowed predictive NLL) and of the Laplace consecutive KL as a score. Two references
score the very observations the policy gathered with a GP's marginal likelihood: the
evidence under the training prior's length-scales alone (knows nothing of the other prior),
and the ratio of the rough prior's evidence to it (an oracle: the ceiling for these data).

    python -m benchmarks.laplace [--campaigns 32] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np
from rich.console import Console
from rich.table import Table
from scipy import stats as scipy_stats

from agents.trained.rl2 import CHECKPOINT, RL2Agent, trace_campaigns, windowed_nll
from agents.training.rl2 import held_out_campaigns
from agents.training.tasks import TaskFamily
from benchmarks.plots import plt, save_figure
from benchmarks.stats import bootstrap_interval

VARIANTS = {"markov (sum Sigma, k=1)": ("markov", 1), "stationary (k=10)": ("stationary", 10)}
ROUGH_LENGTHSCALES = (0.02, 0.05)


def auroc(in_prior: np.ndarray, out_of_prior: np.ndarray) -> float:
    """P(score_ood > score_in), ties counted half (Mann-Whitney U / n m)."""
    u = scipy_stats.mannwhitneyu(out_of_prior, in_prior, alternative="two-sided").statistic
    return float(u / (len(in_prior) * len(out_of_prior)))


def rough_gp_family(family: TaskFamily) -> TaskFamily:
    """The gp groups with much shorter length-scales (standardised as the agent assumes)."""
    groups = tuple(
        dataclasses.replace(g, env=dataclasses.replace(g.env, lengthscales=ROUGH_LENGTHSCALES))
        for g in family.groups
        if g.prior == "gp"
    )
    return dataclasses.replace(family, name="rough-gp", groups=groups)


def gp_evidence(x: np.ndarray, y: np.ndarray, lengthscales: np.ndarray) -> float:
    """Largest log marginal likelihood of ``y`` [T] at ``x`` [T, D] under an isotropic
    squared-exponential GP, over a grid of length-scales and of signal and noise scales
    relative to the campaign's own spread."""
    y = y - y.mean()
    spread = y.std() + 1e-6
    grid = np.array(np.meshgrid(lengthscales, (0.5, 1.0, 2.0), (0.01, 0.1))).reshape(3, -1).T
    length, signal, noise = (grid[:, i, None, None] for i in range(3))
    sq = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    jitter = ((noise * spread) ** 2 + 1e-6) * np.eye(len(y))
    cov = (signal * spread) ** 2 * np.exp(-0.5 * sq / length**2) + jitter
    chol = np.linalg.cholesky(cov)
    white = np.linalg.solve(chol, np.broadcast_to(y[:, None], (len(grid), len(y), 1)))[..., 0]
    log_det = np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(-1)
    return float((-0.5 * (white**2).sum(-1) - log_det - 0.5 * len(y) * np.log(2 * np.pi)).max())


def gp_scores(family: TaskFamily, trace, lengthscales: np.ndarray) -> np.ndarray:
    """``gp_evidence`` of every campaign of ``trace`` (groups in order, D coords each)."""
    per_group = trace.outcome.shape[0] // len(family.groups)
    return np.array(
        [
            gp_evidence(trace.action[b, :, : g.size], trace.outcome[b], lengthscales)
            for i, g in enumerate(family.groups)
            for b in range(i * per_group, (i + 1) * per_group)
        ]
    )


def ood_references(family: TaskFamily, rough: TaskFamily, in_trace, out_trace) -> dict:
    trained = next(g.env.lengthscales for g in family.groups if g.prior == "gp")
    smooth, jagged = np.geomspace(*trained, 4), np.geomspace(*ROUGH_LENGTHSCALES, 3)
    in_smooth, out_smooth = gp_scores(family, in_trace, smooth), gp_scores(rough, out_trace, smooth)
    in_jagged, out_jagged = gp_scores(family, in_trace, jagged), gp_scores(rough, out_trace, jagged)
    return {
        "auroc_gp_evidence": auroc(-in_smooth, -out_smooth),
        "auroc_gp_likelihood_ratio": auroc(in_jagged - in_smooth, out_jagged - out_smooth),
    }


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
        ood = jax.device_get(
            trace(
                agent,
                rough,
                rough_held_out.campaigns,
                rough_held_out.optimum,
                jax.random.key(seed + 1),
            )
        )
        ood_traces[name] = ood
        window = agent.ood_window
        last = -1
        in_nll = windowed_nll(np.asarray(traces[name].nll), window)[:, last]
        out_nll = windowed_nll(np.asarray(ood.nll), window)[:, last]
        in_kl = np.asarray(traces[name].consecutive_kl)[:, -window:].mean(axis=1)
        out_kl = np.asarray(ood.consecutive_kl)[:, -window:].mean(axis=1)
        t = traces[name]
        results["variants"][name] = {
            "entropy": series(np.asarray(t.entropy)[fourier_rows]),
            "consecutive_kl": series(np.asarray(t.consecutive_kl)[fourier_rows]),
            "auroc_predictive_nll": auroc(in_nll, out_nll),
            "auroc_laplace_kl": auroc(in_kl, out_kl),
        }
    first = traces[next(iter(traces))]
    # Every variant's policy acted alike (same network, same keys): one set of observations.
    results["ood_references"] = ood_references(family, rough, first, ood_traces[name])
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
                   "AUROC nll", "AUROC KL"):  # fmt: skip
        table.add_column(column)
    lines = {**results["variants"], "VRNN head (learned)": results["vrnn_baseline"]}
    for name, data in lines.items():
        entropy, kl = data["entropy"]["estimate"], data["consecutive_kl"]["estimate"]
        table.add_row(
            name, f"{entropy[0]:.2f}", f"{entropy[-1]:.2f}",
            f"{np.exp(entropy[-1] - entropy[0]):.2e} (volume)", f"{kl[1]:.3f}", f"{kl[-1]:.3f}",
            f"{data.get('auroc_predictive_nll', float('nan')):.3f}",
            f"{data.get('auroc_laplace_kl', float('nan')):.3f}",
        )  # fmt: skip
    Console().print(table)
    references = results["ood_references"]
    Console().print(
        "OOD AUROC on the same observations: GP evidence under the training length-scales "
        f"{references['auroc_gp_evidence']:.3f}, rough/training GP likelihood ratio (oracle) "
        f"{references['auroc_gp_likelihood_ratio']:.3f}"
    )
    Console().print(f"wrote {args.out / 'laplace.json'} and {args.out / 'laplace.png'}")


if __name__ == "__main__":
    main()
