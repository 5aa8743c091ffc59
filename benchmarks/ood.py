"""OOD score of the hosted continuous agents: in-prior campaigns against another prior's.

In-prior campaigns are fresh held-out tasks of each agent's training groups (``fourier`` and
``gp``, D = 1..4); out-of-prior ones are GP tasks with much shorter length-scales (0.02-0.05
instead of 0.1-0.5). Each agent's own policy gathers the observations (``rl2``: its PPO
policy; ``varibased``: its planner's prior, the policy head mixed with uniform draws, without
the belief-SMC search, the cheap acting the calibration uses), and they are scored with
``agents.belief.ood.trace_scores`` and the agent's model-card calibration: the score the
hosted belief reports after each step (the tests check the ring and the trace agree).
Reported: AUROC after 5, 10 and 20 observations with 99% BCa intervals, and at the same
steps the oracle reference (the rough prior's GP evidence against the training prior's,
which knows the other prior: the ceiling for these data).

    python -m benchmarks.ood [--campaigns 128] [--out benchmarks/results]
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

from agents.belief import ood
from agents.trained.rl2 import RL2Agent, trace_campaigns
from agents.trained.varibased import VariBAsEDAgent
from agents.training.acting import surprise
from agents.training.belief_model import BeliefPlanning
from agents.training.rl2 import held_out_campaigns
from agents.training.tasks import TaskFamily
from agents.training.varibased import VariBAsEDConfig
from benchmarks.plots import plt, save_figure
from benchmarks.stats import auroc, auroc_interval

ROUGH_LENGTHSCALES = (0.02, 0.05)
STEPS = (5, 10, 20)
PERCENTILES = {"p10": 10, "median": 50, "p90": 90}  # bands of the score plot
SEED = 30_000  # neither calibration's seed (rl2: 20,000; varibased: the training held-out)


def rough_gp_family(family: TaskFamily) -> TaskFamily:
    """The gp groups with much shorter length-scales (standardised as the agent assumes)."""
    groups = tuple(
        dataclasses.replace(g, env=dataclasses.replace(g.env, lengthscales=ROUGH_LENGTHSCALES))
        for g in family.groups
        if g.prior == "gp"
    )
    return dataclasses.replace(family, name="rough-gp", groups=groups)


def rl2_observations(agent: RL2Agent, family: TaskFamily, per_group: int, seed: int):
    held_out = held_out_campaigns(family, seed, per_group)
    trace = jax.jit(trace_campaigns, static_argnums=(0, 1))(
        agent, family, held_out.campaigns, held_out.optimum, jax.random.key(seed)
    )
    return np.asarray(trace.action), np.asarray(trace.outcome)


def varibased_observations(agent: VariBAsEDAgent, family: TaskFamily, per_group: int, seed: int):
    planning = BeliefPlanning(agent.net, family, agent.uniform_share)  # the hosted rule
    smc = VariBAsEDConfig(**agent.card["hyperparameters"]).smc()
    task_keys = jax.random.split(jax.random.key(seed), per_group)
    campaigns = surprise(planning, smc, agent.params, task_keys, jax.random.key(seed + 1))
    return np.asarray(campaigns.action), np.asarray(campaigns.outcome)


def evaluate(calibration: dict, in_prior, out_of_prior) -> dict:
    """AUROC per step of the agent's score, and the oracle's."""
    scores = [ood.trace_scores(calibration, *observed) for observed in (in_prior, out_of_prior)]
    result = {"auroc": {}, "campaigns": [len(s) for s in scores]}
    for t in STEPS:
        interval = auroc_interval(scores[0][:, t - 1], scores[1][:, t - 1])
        result["auroc"][str(t)] = interval._asdict()
    jagged = np.geomspace(*ROUGH_LENGTHSCALES, ood.LENGTHSCALE_STEPS).tolist()
    ratio = [
        ood.surprise_per_step(*observed, calibration["lengthscales"])
        - ood.surprise_per_step(*observed, jagged)
        for observed in (in_prior, out_of_prior)
    ]
    result["oracle_auroc"] = {str(t): auroc(*(r[:, t - 1] for r in ratio)) for t in STEPS}
    result["score_by_step"] = {
        name: {k: np.percentile(s, q, axis=0).round(3).tolist() for k, q in PERCENTILES.items()}
        for name, s in zip(("in_prior", "out_of_prior"), scores, strict=True)
    }
    return result


def run(per_group: int, out: Path) -> dict:
    started = time.monotonic()
    results: dict = {"campaigns_per_group": per_group, "seed": SEED, "agents": {}}
    agents = {
        "rl2": (RL2Agent(), rl2_observations),
        "varibased": (VariBAsEDAgent(), varibased_observations),
    }
    for name, (agent, observations) in agents.items():
        rough = rough_gp_family(agent.family)
        in_prior = observations(agent, agent.family, per_group, SEED)
        out_of_prior = observations(agent, rough, per_group, SEED + 2)
        results["agents"][name] = evaluate(agent.ood, in_prior, out_of_prior)
    results["wall_s"] = round(time.monotonic() - started, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ood.json").write_text(json.dumps(results, indent=2) + "\n")
    plot(results, out / "ood.png")
    return results


def plot(results: dict, path: Path) -> None:
    fig, axes = plt.subplots(1, len(results["agents"]), figsize=(10, 3.5), sharey=True)
    for ax, (name, result) in zip(axes, results["agents"].items(), strict=True):
        for group, style in (("in_prior", "tab:blue"), ("out_of_prior", "tab:red")):
            s = result["score_by_step"][group]
            steps = np.arange(1, len(s["median"]) + 1)
            ax.plot(steps, s["median"], color=style, label=group.replace("_", " "))
            ax.fill_between(steps, s["p10"], s["p90"], color=style, alpha=0.2)
        ax.set_title(f"{name}: AUROC {result['auroc']['20']['estimate']:.3f} at t=20")
        ax.set_xlabel("observations t")
        ax.set_yscale("symlog", linthresh=1.0)
    axes[0].set_ylabel("OOD score (median, 10-90%)")
    axes[0].legend(fontsize=8)
    fig.suptitle("OOD score on held-out in-prior vs rough-GP campaigns")
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--campaigns", type=int, default=128, help="held-out campaigns per group")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    results = run(args.campaigns, args.out)
    table = Table(title="OOD AUROC, in-prior vs rough GP (99% BCa); target >= 0.9")
    for column in ("agent", *(f"t={t}" for t in STEPS)):
        table.add_column(column)
    for name, result in results["agents"].items():
        oracle = result["oracle_auroc"]
        cells = [
            f"{a['estimate']:.3f} [{a['lo']:.3f}, {a['hi']:.3f}]\noracle {oracle[t]:.3f}"
            for t, a in result["auroc"].items()
        ]
        table.add_row(name, *cells)
    Console().print(table)
    Console().print(f"wrote {args.out / 'ood.json'} and {args.out / 'ood.png'}")


if __name__ == "__main__":
    main()
