"""``train``: run VariBAsED for one shipped agent and write its checkpoint and model card.

Typer-compatible (every parameter has a default and a plain type), so the CLI can wire it
as ``app.command("train")(train)`` or call it with parsed options:

    train(agent="varibased-bandit", steps=200_000, seed=0, minutes=30.0)

Files written (``out_dir`` defaults to ``agents/checkpoints/``):
``<agent>.msgpack`` (network config + the parameters of the evaluation with the lowest
held-out regret, flax msgpack, ~1 MB) and ``<agent>.json``
(the model card: command, seed, prior, hyperparameters, wall time, metrics, date, the
outcome statistics the hosted agent needs, and for Bernoulli bandits the belief's gap to the
exact posterior). A resumable training state (parameters, optimiser, buffer, streams) goes
to ``<work_dir>/<agent>.state`` after every evaluation; ``resume=True`` continues from it.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from agents import outcome_scale
from agents.belief import ood
from agents.networks.model import NetworkConfig, params_from_bytes, params_to_bytes
from agents.planning.smc import SMCConfig
from agents.training.acting import (
    OOD_WINDOW,
    bandit_belief_gap,
    campaign_cells,
    held_out_regret,
    surprise,
    windowed_mean,
)
from agents.training.belief_model import BeliefPlanning
from agents.training.tasks import Group, TaskFamily, bandit_family, continuous_family
from agents.training.varibased import TrainState, VariBAsED, VariBAsEDConfig, parallel_envs

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
WORK_DIR = Path(".basil") / "train"
HELD_OUT_SEED = 1_000_003  # task keys for held-out regret; training keys derive from `seed`


# The shipped agents are trained on a shared 2-core CPU, where compiling the training step
# dominates a 30-minute budget: a narrower network than source App. 4.C.4 (2 S5 layers,
# 64-32 MLPs instead of 4 layers and 128-64-32); ``NetworkConfig`` defaults are the source's.
CPU_NETWORK = dict(
    features=32, state_size=16, num_layers=2, embed_widths=(64, 32), head_widths=(64, 32)
)


def preset(agent: str, particles: int, depth: int) -> tuple[TaskFamily, VariBAsEDConfig, dict]:
    """The task family, training settings and network overrides of a shipped agent."""
    if agent == "varibased-bandit":
        # Every segment is one whole task (unroll = horizon, a one-segment buffer), so each
        # window is encoded from its task's reset rather than a stale cached carry, and 47 of
        # its positions feed the loss; 64 streams, because the belief learns per task seen.
        # The KL weight is 100x below Table 4.1: at 0.01 the
        # belief collapsed onto its prior (the per-step information in a Bernoulli outcome is
        # a few hundredths of a nat). The value loss is down-weighted because returns reach
        # 50 reward units and its noise swamped the shared state embedding.
        config = VariBAsEDConfig(
            envs_per_group=16,
            unroll=50,
            updates_per_iteration=8,
            batch_windows=32,
            burn_in=0,
            unroll_window=47,
            decode_window=4,
            buffer_age=1,
            particles=particles,
            depth=depth,
            value_coef=0.05,
            entropy_coef=3e-3,
            kl_coef=1e-4,
            explore=0.1,
        )
        return bandit_family(), config, CPU_NETWORK | {"mix_widths": (64,)}
    if agent == "varibased":
        # The bandit's lessons, carried over: whole-task windows encoded from the reset
        # (unroll = horizon, a one-segment buffer), 64 streams, mixed input embeddings (the
        # summary must pair each design with its outcome), a small KL weight, a down-weighted
        # value loss (returns reach tens of standardised units) and 10% uniform designs. The
        # KL weight is 10x the bandit's: a Gaussian outcome carries more per step than a coin.
        # Eight uniform designs per step are decoded too (``VariBAsEDConfig.query_points``). The
        # outcome decoder attends over the task's 20 observations (``NetworkConfig.memory``):
        # trained from scratch for 45 minutes it reached a held-out regret of 22.1, where the
        # latent-only decoder reached 25.9 in 54 minutes (24 from scratch, 30 fine-tuning).
        # With ``--decay`` the uniform designs anneal to none with the learning rate: a 7-minute
        # cooldown of that kind took the held-out regret from 22.14 to 21.63.
        config = VariBAsEDConfig(
            envs_per_group=8,
            unroll=20,
            updates_per_iteration=8,
            batch_windows=32,
            burn_in=0,
            unroll_window=17,
            decode_window=4,
            buffer_age=1,
            particles=particles,
            depth=depth,
            value_coef=0.05,
            kl_coef=1e-3,
            explore=0.1,
            final_explore_fraction=0.0,
            query_points=8,
        )
        return continuous_family(), config, CPU_NETWORK | {"mix_widths": (64,), "memory": 20}
    raise ValueError(f"no training preset for agent {agent!r}; known: varibased, varibased-bandit")


class CellRegret(NamedTuple):
    """Per-task held-out regret of one group and reward mode, in the raw units of the prior."""

    group: Group
    mode: str
    final_simple_regret: np.ndarray  # [tasks]
    cumulative_regret: np.ndarray  # [tasks]

    @property
    def name(self) -> str:
        return f"{self.group.prior}-{self.group.size}-{self.mode}"


def held_out_cells(
    alg: VariBAsED, params, tasks: int, seed: int = HELD_OUT_SEED
) -> list[CellRegret]:
    """Every group and reward mode run on the same ``tasks`` task keys of ``seed``, acting as
    the hosted agent does (greedy root atom)."""
    modes = alg.family.reward_modes
    task_keys = jax.random.split(jax.random.key(seed), tasks)
    regret = held_out_regret(
        alg.planning,
        alg.config.smc(),
        params,
        task_keys,
        jax.random.key(seed + 1),
        modes=modes,
        frame_reference=alg.frame_reference,
    )
    simple = np.asarray(regret.simple[:, -1]).reshape(-1, tasks)
    cumulative = np.asarray(regret.cumulative[:, -1]).reshape(-1, tasks)
    cells = campaign_cells(alg.family, modes)
    return [
        CellRegret(group, mode, s, c)
        for (group, mode), s, c in zip(cells, simple, cumulative, strict=True)
    ]


def evaluate(alg: VariBAsED, params, tasks: int, seed: int = HELD_OUT_SEED) -> dict:
    """Held-out regret per group and reward mode: mean final simple and cumulative regret."""
    return {
        cell.name: {
            "simple_regret": round(float(cell.final_simple_regret.mean()), 5),
            "cumulative_regret": round(float(cell.cumulative_regret.mean()), 5),
        }
        for cell in held_out_cells(alg, params, tasks, seed)
    }


class _Best(NamedTuple):
    """The parameters shipped: held-out regret can fall, then rise again as training goes on
    (the continuous varibased run of 2026-12-15 went 33.4 -> 29.7 -> 34.1)."""

    regret: float
    iteration: int
    params: Any
    held_out: dict


def _mean_regret(results: dict) -> float:
    return float(np.mean([r["cumulative_regret"] for r in results.values()]))


def save_state(path: Path, state: TrainState) -> None:
    """The whole training state as msgpack (typed PRNG keys stored as raw key data)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    plain = state._replace(key=jax.random.key_data(state.key))
    path.write_bytes(flax.serialization.to_bytes(plain))


def load_state(path: Path, template: TrainState) -> TrainState:
    plain = template._replace(key=jax.random.key_data(template.key))
    restored = flax.serialization.from_bytes(plain, path.read_bytes())
    return restored._replace(key=jax.random.wrap_key_data(restored.key))


def train(
    agent: str = "varibased-bandit",
    steps: int = 100_000,
    seed: int = 0,
    minutes: float = 30.0,
    particles: int = 16,
    depth: int = 2,
    eval_every: int = 20,
    eval_tasks: int = 32,
    out_dir: Path = CHECKPOINTS,
    work_dir: Path = WORK_DIR,
    resume: bool = False,
    init_from: Path | None = None,
    learning_rate: float | None = None,
    decay: bool = False,
    hosted_frame: bool = False,
    memory: int | None = None,
) -> Path:
    """Train ``agent`` for ``steps`` env steps (or ``minutes`` of wall time, whichever comes
    first); returns the checkpoint path. Held-out regret every ``eval_every`` iterations.

    ``init_from`` starts from a checkpoint's parameters (same network; fresh optimiser and
    streams) and its model card's history is carried into the new card, so a fine-tuned
    agent's card still gives its whole training time. ``learning_rate`` replaces the
    preset's; ``decay`` cosine-decays it to a tenth over the ``steps`` of this run, and
    the preset's exploration to its ``final_explore_fraction``.
    ``hosted_frame`` (with an ``init_from`` whose card has an ``outcome_reference``) trains
    and evaluates in the data frame the hosted agent uses, and keeps that reference.
    ``memory`` replaces the preset's number of remembered observations the outcome decoder
    attends over (``NetworkConfig.memory``; 0: none)."""
    console = Console(stderr=True)
    # Compiling the training step dominates short runs on a CPU: keep compiled executables.
    jax.config.update("jax_compilation_cache_dir", str(Path(work_dir) / "jax-cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    family, config, network = preset(agent, particles, depth)
    steps_per_iteration = parallel_envs(config, family) * config.unroll
    iterations = max(1, steps // steps_per_iteration)
    config = dataclasses.replace(
        config,
        learning_rate=config.learning_rate if learning_rate is None else learning_rate,
        decay_updates=iterations * config.updates_per_iteration if decay else 0,
    )
    network = network if memory is None else network | {"memory": memory}
    net_config = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **network)
    reference = _init_card(init_from).get("outcome_reference") if hosted_frame else None
    if hosted_frame and reference is None:
        raise ValueError("hosted_frame needs init_from a card with an outcome_reference")
    frame = None if reference is None else frame_reference_table(reference, family)
    alg = VariBAsED(net_config, family, config, frame)
    state = alg.init(jax.random.key(seed))
    warm_start = None
    if init_from is not None:
        state, warm_start = _warm_started(alg, state, Path(init_from), seed)
        console.print(f"starting from the parameters of {init_from}")
    state_path = Path(work_dir) / f"{agent}.state"
    if resume and state_path.exists():
        state = load_state(state_path, state)
        console.print(f"resumed from {state_path} at iteration {int(state.iteration)}")
    start, history, held_out = time.time(), [], {}
    best: _Best | None = None
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}"),
        TextColumn("steps/s {task.fields[rate]:.0f}"),
        TextColumn("{task.fields[losses]}"),
        TextColumn("regret {task.fields[regret]}"),
        TimeElapsedColumn(),
    )
    first = int(state.iteration)
    with Progress(*columns, console=console) as progress:
        bar = progress.add_task(
            agent, total=iterations * steps_per_iteration, rate=0.0, losses="", regret="-"
        )
        for iteration in range(first, iterations):
            tick = time.time()
            state, metrics = alg.iterate(state)
            metrics = jax.device_get(metrics)
            record = {k: round(float(v), 5) for k, v in metrics._asdict().items()}
            record.update(
                iteration=iteration + 1,
                env_steps=(iteration + 1) * steps_per_iteration,
                wall_s=time.time() - start,
            )
            history.append(record)
            if (iteration + 1) % eval_every == 0 or iteration + 1 == iterations:
                save_state(state_path, state)
                held_out = evaluate(alg, state.params, eval_tasks)
                record["held_out_cumulative_regret"] = _mean_regret(held_out)
                if best is None or record["held_out_cumulative_regret"] < best.regret:
                    best = _Best(
                        record["held_out_cumulative_regret"], iteration + 1, state.params, held_out
                    )
                progress.console.print(json.dumps(record))  # a line per evaluation in logs
            losses = " ".join(
                f"{k[:6]} {record[k]:.3g}"
                for k in ("value_loss", "policy_loss", "log_likelihood", "kl")
            )
            regret = record.get("held_out_cumulative_regret")
            progress.update(
                bar,
                completed=record["env_steps"],
                rate=steps_per_iteration / max(time.time() - tick, 1e-9),
                losses=losses,
                **({"regret": f"{regret:.3f}"} if regret is not None else {}),
            )
            if time.time() - start > 60.0 * minutes:
                console.print(f"stopping at the {minutes} min wall-time limit")
                break
    save_state(state_path, state)
    wall = time.time() - start
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if best is None:
        best = _Best(float("nan"), int(state.iteration), state.params,
                     held_out or evaluate(alg, state.params, eval_tasks))  # fmt: skip
    checkpoint = out_dir / f"{agent}.msgpack"
    checkpoint.write_bytes(params_to_bytes(net_config, best.params))
    call = dict(
        agent=agent,
        steps=steps,
        seed=seed,
        minutes=minutes,
        particles=particles,
        depth=depth,
        eval_every=eval_every,
        eval_tasks=eval_tasks,
        resume=resume,
        init_from=None if init_from is None else str(init_from),
        learning_rate=learning_rate,
        decay=decay,
        hosted_frame=hosted_frame,
        memory=memory,
    )
    earlier_wall = warm_start["total_wall_time_s"] if warm_start else 0.0
    card = {
        "agent": agent,
        "command": " ".join(sys.argv),
        "call": "train(" + ", ".join(f"{k}={v!r}" for k, v in call.items()) + ")",
        "seed": seed,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "prior": family.to_json(),
        "network": net_config.to_json(),
        "hyperparameters": dataclasses.asdict(config),
        # The hosted agent's budget when a request names none: the one it acted with here,
        # until `benchmarks.planning_budget` on non-benchmark seeds finds a better one (the
        # shipped varibased card records that choice in `planner_default_chosen_by`; the
        # bandit's card keeps the 64 x 4 that cards were written with before).
        "planner_default": {"particles": particles, "depth": depth},
        "wall_time_s": round(wall, 1),
        "total_wall_time_s": round(earlier_wall + wall, 1),
        "warm_start": warm_start,
        "env_steps": history[-1]["env_steps"] if history else 0,
        "iterations": int(state.iteration),
        "device": jax.devices()[0].device_kind,
        "final_losses": history[-1] if history else {},
        "selected": {
            "iteration": best.iteration,
            "held_out_cumulative_regret": best.regret,
            "rule": "the evaluation with the lowest mean held-out cumulative regret "
            "(the training's held-out seed, never the benchmark's)",
        },
        "held_out": {"seed": HELD_OUT_SEED, "tasks_per_cell": eval_tasks, "regret": best.held_out},
        "learning_curve": _learning_curve(history),
        "ood_statistics": ood_statistics(alg.planning, alg.config.smc(), best.params),
    }
    if family.outcome_kind == "bernoulli":
        card["belief_gap"] = belief_gap(alg, best.params)
    elif reference is not None:  # the frame it was trained in
        card["outcome_reference"] = reference
    else:
        card["outcome_reference"] = outcome_reference(alg.planning, alg.config.smc(), best.params)
    (out_dir / f"{agent}.json").write_text(json.dumps(card, indent=2) + "\n")
    console.print(f"wrote {checkpoint} ({checkpoint.stat().st_size / 1e6:.2f} MB), {wall:.0f} s")
    return checkpoint


def _warm_started(alg: VariBAsED, state: TrainState, checkpoint: Path, seed: int):
    """``state`` with the checkpoint's parameters, a fresh optimiser and streams acting on
    them; and what the checkpoint's card says of the training that made it."""
    net_config, params = params_from_bytes(checkpoint.read_bytes())
    if net_config != alg.net_config:
        raise ValueError(f"{checkpoint} holds another network: {net_config.to_json()}")
    streams = alg.init_streams(params, jax.random.fold_in(jax.random.key(seed), 1))
    state = state._replace(params=params, opt_state=alg.optimizer.init(params), streams=streams)
    card = _init_card(checkpoint)
    wall = card.get("total_wall_time_s", card.get("wall_time_s", 0.0))
    earlier = {k: card.get(k) for k in ("call", "date", "wall_time_s", "env_steps", "warm_start")}
    return state, {"checkpoint": checkpoint.name, "total_wall_time_s": wall, "earlier": earlier}


def _init_card(checkpoint: Path | None) -> dict:
    """The model card beside a checkpoint ({} when there is none)."""
    card_path = None if checkpoint is None else Path(checkpoint).with_suffix(".json")
    return json.loads(card_path.read_text()) if card_path and card_path.exists() else {}


def frame_reference_table(reference: dict, family: TaskFamily) -> jax.Array:
    """A card's ``outcome_reference`` as [A + 1, 2, 2, T] (size, best_found, mean/std, n):
    the groups of the family's first prior, which the hosted agent uses for any campaign."""
    table = np.ones((family.action_dim + 1, 2, 2, family.horizon), np.float32)
    for row in reference["groups"]:
        if row["prior"] == family.groups[0].prior:
            table[row["size"], int(row["mode"] == "best_found")] = row["mean"], row["std"]
    return jnp.asarray(table)


def _learning_curve(history: list[dict], points: int = 50) -> list[dict]:
    """About ``points`` training records, evenly spaced, and every record that carries a
    held-out evaluation (thinning alone would drop most of those)."""
    stride = max(1, len(history) // points)
    return [
        record
        for i, record in enumerate(history)
        if i % stride == 0 or "held_out_cumulative_regret" in record
    ]


def belief_gap(alg: VariBAsED, params, tasks: int = 64, seed: int = HELD_OUT_SEED) -> dict:
    """Per group, the mean absolute gap between the learned and the exact Beta(1, 1)
    posterior predictive along random-pull campaigns (``acting.bandit_belief_gap``)."""
    task_keys = jax.random.split(jax.random.key(seed + 31), tasks)
    gap = np.asarray(bandit_belief_gap(alg.planning, params, task_keys, jax.random.key(seed)))
    return {
        "tasks": tasks,
        "mean_abs_gap": {
            f"{g.prior}-{g.size}": round(float(v), 5)
            for g, v in zip(alg.family.groups, gap.mean(axis=1), strict=True)
        },
    }


def outcome_reference(
    planning: BeliefPlanning, smc: SMCConfig, params, tasks: int = 64, seed: int = HELD_OUT_SEED
) -> dict:
    """What the hosted agent standardises a campaign's outcomes to (``agents.outcome_scale``):
    per group and reward mode, the running mean and spread of its own standardised outcomes
    on held-out campaigns, acting as it is hosted."""
    modes = planning.family.reward_modes
    task_keys = jax.random.split(jax.random.key(seed + 104_729), tasks)
    regret = held_out_regret(
        planning, smc, params, task_keys, jax.random.key(seed + 1), modes=modes
    )
    cells = [
        (group.prior, group.size, mode)
        for group, mode in campaign_cells(planning.family, modes)
        for _ in range(tasks)
    ]
    groups = outcome_scale.reference_table(np.asarray(regret.outcome), cells)
    return {"groups": groups, "tasks": tasks, "seed": seed}


def ood_statistics(
    planning: BeliefPlanning, smc: SMCConfig, params, tasks: int = 64, seed: int = HELD_OUT_SEED
) -> dict:
    """The OOD score's in-prior reference, per step, from policy campaigns on held-out tasks
    (the hosted agent standardises a campaign's score against it): the GP-evidence surprise
    of the recent observations (``agents.belief.ood``), or for binary outcomes, which a GP
    does not model, the windowed predictive NLL."""
    task_keys = jax.random.split(jax.random.key(seed + 7919), tasks)
    campaigns = surprise(planning, smc, params, task_keys, jax.random.key(seed))
    provenance = {"campaigns": int(campaigns.outcome.shape[0]), "seed": seed}
    if planning.family.outcome_kind != "bernoulli":
        scales = ood.training_lengthscales(planning.family)
        observed = np.asarray(campaigns.action), np.asarray(campaigns.outcome)
        return ood.statistics(*observed, scales) | provenance
    scores = np.asarray(windowed_mean(campaigns.nll))
    return {
        "score": "predictive-nll",
        "window": OOD_WINDOW,
        "mean": [round(float(v), 5) for v in np.mean(scores, axis=0)],
        "std": [round(float(v), 5) for v in np.maximum(np.std(scores, axis=0), 1e-3)],
    } | provenance
