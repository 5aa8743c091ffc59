"""The benchmark harness behind ``basil bench``: every agent on the same tasks, in-process.

A *suite* is one batch of tasks drawn from a simulator prior with one vmapped call; every
agent then runs one campaign per task through the ``Agent`` interface (``init_belief``,
``propose(count=1)`` with nothing pending, ``update``), with the same per-(task, step) PRNG
keys for every agent. Agents keep their beliefs in numpy, so the agent calls are a Python
loop over steps x tasks; outcomes and noise-free values of a whole step are one vmapped call.

Regret is measured on noise-free values: simple regret at step t is ``optimum - best value
among the first t experiments``, cumulative regret is ``sum_t (optimum - value_t)``. The
optimum of a task is the prior's (exact for fourier, bandit and pool, a dense search for gp)
raised to the best value any agent found, so an approximate optimum never gives negative
regret. Bandits also report the Bayes regret against the exact dynamic-programming value.

Run ``python -m benchmarks.harness --help``; ``bench`` is the typer command.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

import simulators
from agents import registry
from agents.base import Agent, PlanningBudget, configure_belief
from agents.space import DesignSpace
from benchmarks import stats

PRIORS = ("fourier", "gp", "bandit", "gridworld", "pool")
REWARDS = ("cumulative", "best_found")
REPORT_STEPS = (1, 5, 10, 20)
POOL_SIZE = 256  # candidates of a synthetic pool
POOL_TOP_FRACTION = 0.01  # "experiments to reach the top 1% of the pool"
QUICK_TASKS, DEFAULT_TASKS = 24, 128
DEFAULT_AGENTS = "random,gp-ei,gp-ucb"
_NO_BUDGET = PlanningBudget()

Kind = Literal["box", "arms", "pool"]


# --- agents --------------------------------------------------------------------------------


def optional_agents() -> dict[str, Callable[[], Agent]]:
    """Agents that exist only with the ``bench`` extra (torch + botorch) installed."""
    try:
        from benchmarks import botorch_agents
    except ImportError:
        return {}
    return botorch_agents.AGENTS


def available_agents() -> list[str]:
    return sorted({*registry.agent_ids(), *optional_agents()})


def resolve_agent(agent_id: str) -> Agent:
    """A registry agent, else an optional one (torch is imported only when asked for)."""
    if agent_id in registry.agent_ids():
        return registry.get_agent(agent_id)
    extra = optional_agents()
    if agent_id not in extra:
        hint = "" if extra else " (botorch-logei and botorch-ucb need the 'bench' extra)"
        raise ValueError(f"unknown agent {agent_id!r}; available: {available_agents()}{hint}")
    return extra[agent_id]()


# --- suites --------------------------------------------------------------------------------


def _box_space(names: Sequence[str]) -> DesignSpace:
    return DesignSpace.build(
        [{"name": n, "type": "continuous", "low": 0.0, "high": 1.0} for n in names]
    )


def _pool_space(names: Sequence[str], candidates: np.ndarray) -> DesignSpace:
    rows = [dict(zip(names, row, strict=True)) for row in candidates.astype(float).tolist()]
    return DesignSpace.build(_box_space(names).parameters, rows)


@dataclass(frozen=True, eq=False)
class Suite:
    """The tasks every agent faces and the vmapped functions that score actions on them."""

    prior: str
    kind: Kind
    env: Any
    tasks: Any  # batched task pytree, leading axis = task
    spaces: tuple[DesignSpace, ...]  # per task (pool tasks carry their own candidates)
    optimum: np.ndarray  # [N] the prior's optimum of each task

    @property
    def size(self) -> int:
        return len(self.spaces)

    def actions(self, points: np.ndarray, indices: np.ndarray) -> jax.Array:
        """Frame proposals of one step [N, frame_dim] -> the prior's actions [N]."""
        if self.kind == "box":
            return jnp.asarray(points, jnp.float32)
        if self.kind == "arms":
            return jnp.asarray(np.argmax(points, axis=1), jnp.int32)
        return jnp.asarray(indices, jnp.int32)

    @cached_property
    def _truth(self) -> Callable[[Any, jax.Array], jax.Array]:
        if self.kind == "box":
            return jax.jit(jax.vmap(self.env.value))
        if self.kind == "arms":
            return jax.jit(jax.vmap(lambda task, arm: self.env.arm_means(task)[arm]))
        return jax.jit(jax.vmap(lambda task, index: task.values[index]))

    @cached_property
    def _observe(self) -> Callable[[jax.Array, Any, jax.Array], jax.Array]:
        env = self.env

        def observe(key: jax.Array, task: Any, action: jax.Array) -> jax.Array:
            reset_key, step_key = jax.random.split(key)
            state, _ = env.reset(reset_key, task)
            _, timestep = env.step(step_key, state, action, task)
            return timestep.observation[0]

        return jax.jit(jax.vmap(observe))

    def values(self, actions: jax.Array) -> np.ndarray:
        """Noise-free value of every task's action [N] (what regret is measured on)."""
        return np.asarray(self._truth(self.tasks, actions), float)

    def outcomes(self, key: jax.Array, actions: jax.Array) -> np.ndarray:
        """What the lab reports for every task's action [N] (noisy / Bernoulli draws)."""
        keys = jax.random.split(key, self.size)
        return np.asarray(self._observe(keys, self.tasks, actions), float)

    @cached_property
    def bayes_optimal_value(self) -> float | None:
        """Expected total reward of the Bayes-optimal policy (Beta-Bernoulli bandits only)."""
        if self.kind != "arms" or self.env.prior != "beta":
            return None
        from agents.baselines.bayes_optimal import bayes_optimal_value

        try:
            return bayes_optimal_value(self.env.arms, self.env.horizon, self.env.a, self.env.b)
        except ValueError:  # the DP refuses lattices it cannot hold in memory
            return None


def build_suite(
    prior: str,
    *,
    dims: int,
    arms: int,
    steps: int,
    tasks: int,
    seed: int,
    pool_csv: Path | None = None,
) -> Suite:
    """Sample ``tasks`` tasks of ``prior`` with one vmapped call (deterministic in ``seed``)."""
    if prior == "gridworld":
        raise ValueError(
            "gridworld campaigns are episodic (moves, positions, episodes), and no agent offers "
            "an episodic interface yet: the Agent interface proposes experiments only. The "
            "trained agents (varibased, rl2) will bring one; until then use fourier, gp, "
            "bandit or pool."
        )
    if prior not in PRIORS:
        raise ValueError(f"unknown prior {prior!r}; priors: {list(PRIORS)}")
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 0), tasks)
    if prior == "bandit":
        env = simulators.make("bandit", arms=arms, horizon=steps)
        batch = jax.jit(jax.vmap(env.sample_task))(keys)
        space = DesignSpace.build(
            [{"name": "arm", "type": "categorical", "choices": list(range(arms))}]
        )
        optimum = jax.jit(jax.vmap(env.best_arm_value))(batch)
        return Suite(prior, "arms", env, batch, (space,) * tasks, np.asarray(optimum, float))
    if prior == "pool":
        settings = {"csv": str(pool_csv)} if pool_csv else {"dims": dims, "size": POOL_SIZE}
        env = simulators.make("pool", horizon=steps, **settings)
        if steps > env.size:
            raise ValueError(f"{steps} steps cannot be taken in a pool of {env.size} candidates")
        batch = jax.jit(jax.vmap(env.sample_task))(keys)
        names = env.names or tuple(f"x{i}" for i in range(env.dims))
        candidates = np.asarray(batch.candidates)
        if env.table is not None:  # a CSV pool: every task is the same table
            spaces = (_pool_space(names, candidates[0]),) * tasks
        else:
            spaces = tuple(_pool_space(names, c) for c in candidates)
        optimum = jax.jit(jax.vmap(env.optimum))(batch)[1]
        return Suite(prior, "pool", env, batch, spaces, np.asarray(optimum, float))
    env = simulators.make(prior, dims=dims, horizon=steps)
    batch = jax.jit(jax.vmap(env.sample_task))(keys)
    optimum = jax.jit(jax.vmap(env.optimum))(batch)[1]
    space = _box_space([f"x{i}" for i in range(dims)])
    return Suite(prior, "box", env, batch, (space,) * tasks, np.asarray(optimum, float))


# --- campaigns -----------------------------------------------------------------------------


class AgentRun(NamedTuple):
    values: np.ndarray  # [N, T] noise-free value of every experiment
    outcomes: np.ndarray  # [N, T] what the agent observed
    seconds: np.ndarray  # [N, T] wall time of every proposal
    takes_reward: bool
    update_seconds: np.ndarray  # [N, T] wall time of every update (GP agents refit there)


def campaign_seed(seed: int, task: int) -> int:
    """The ``init_belief`` seed of campaign ``task``: distinct per task, same for every agent."""
    return int(np.random.SeedSequence([seed, task]).generate_state(1)[0])


def run_agent(
    agent: Agent,
    suite: Suite,
    steps: int,
    seed: int,
    reward: str = "best_found",
    advance: Callable[[int], None] = lambda n: None,
    inspect: Callable[[int, list, np.ndarray], None] | None = None,
) -> AgentRun:
    """One campaign per task, steps outer and tasks inner so each step scores all tasks at once.
    ``advance(n)`` is told after every step that ``n`` more proposals are done;
    ``inspect(t, beliefs, points)`` sees each step's proposals beside the beliefs that made them."""
    root = jax.random.key(seed)
    propose_root, outcome_root = jax.random.fold_in(root, 1), jax.random.fold_in(root, 2)
    beliefs, takes_reward = [], False
    for i, space in enumerate(suite.spaces):
        belief, takes_reward = configure_belief(
            agent.init_belief(space, campaign_seed(seed, i)), steps, reward
        )
        beliefs.append(belief)
    measured = [np.zeros(len(s.pool), bool) if s.is_pool else None for s in suite.spaces]
    frame_dim = suite.spaces[0].frame_dim
    nothing_pending = np.zeros((0, frame_dim))
    values, outcomes, seconds, update_seconds = (np.zeros((suite.size, steps)) for _ in range(4))
    for t in range(steps):
        points = np.zeros((suite.size, frame_dim))
        indices = np.zeros(suite.size, int)
        for i, space in enumerate(suite.spaces):
            key = jax.random.fold_in(jax.random.fold_in(propose_root, i), t)
            start = time.perf_counter()
            proposal = agent.propose(
                space, beliefs[i], nothing_pending, 1, _NO_BUDGET, key, measured[i]
            )
            points[i] = np.asarray(proposal.points)[0]
            seconds[i, t] = time.perf_counter() - start
            if space.is_pool:
                indices[i] = _pool_index(agent, proposal.candidate_index, measured[i])
                points[i] = space.pool[indices[i]]
        if inspect is not None:
            inspect(t, beliefs, points)
        actions = suite.actions(points, indices)
        values[:, t] = suite.values(actions)
        outcomes[:, t] = suite.outcomes(jax.random.fold_in(outcome_root, t), actions)
        for i, space in enumerate(suite.spaces):
            start = time.perf_counter()
            beliefs[i] = agent.update(space, beliefs[i], points[i], float(outcomes[i, t]))
            update_seconds[i, t] = time.perf_counter() - start
        advance(suite.size)
    return AgentRun(values, outcomes, seconds, takes_reward, update_seconds)


def _pool_index(agent: Agent, candidate_index: np.ndarray | None, measured: np.ndarray) -> int:
    if candidate_index is None:
        raise ValueError(f"{agent.id} proposed in a pool campaign without a candidate_index")
    index = int(np.asarray(candidate_index)[0])
    if measured[index]:
        raise ValueError(f"{agent.id} re-proposed pool candidate {index}, already measured")
    measured[index] = True
    return index


# --- metrics -------------------------------------------------------------------------------


def report_steps(steps: int) -> list[int]:
    return sorted({t for t in REPORT_STEPS if t <= steps} | {steps})


def steps_to_top(values: np.ndarray, pool_values: np.ndarray, fraction: float) -> np.ndarray:
    """Experiments until a candidate of the pool's top ``fraction`` was measured [N]
    (``T + 1`` when none was within the campaign)."""
    ranked = -np.sort(-pool_values, axis=1)
    threshold = ranked[:, max(int(np.ceil(fraction * ranked.shape[1])) - 1, 0)]
    hit = values >= threshold[:, None]
    return np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, values.shape[1] + 1)


def summarize_run(
    agent_id: str, run: AgentRun, suite: Suite, optimum: np.ndarray, settings: dict[str, Any]
) -> dict[str, Any]:
    """The JSON row of one agent (schema in the module docstring of ``bench``)."""
    steps = run.values.shape[1]
    simple = optimum[:, None] - np.maximum.accumulate(run.values, axis=1)  # [N, T]
    cumulative = np.sum(optimum[:, None] - run.values, axis=1)  # [N]
    row: dict[str, Any] = {
        "agent": agent_id,
        **settings,
        "reward_used": run.takes_reward,
        "simple_regret": {
            str(t): stats.median_summary(simple[:, t - 1]) for t in report_steps(steps)
        },
        "cumulative_regret": stats.mean_summary(cumulative),
        "seconds_per_proposal": {
            "median": float(np.median(run.seconds)),
            "mean": float(np.mean(run.seconds)),
        },
        "seconds_per_update": {
            "median": float(np.median(run.update_seconds)),
            "mean": float(np.mean(run.update_seconds)),
        },
        "simple_regret_curve": [stats.median_summary(simple[:, t]) for t in range(steps)],
        "per_task": {
            "final_simple_regret": simple[:, -1].tolist(),
            "cumulative_regret": cumulative.tolist(),
        },
    }
    if suite.bayes_optimal_value is not None:
        # Expected reward of the pulled arms: unbiased for the total reward, less noisy.
        totals = run.values.sum(axis=1)
        row["bayes_regret"] = {
            "mean": suite.bayes_optimal_value - float(np.mean(totals)),
            "se": stats.standard_error(totals),
            "bayes_optimal_value": suite.bayes_optimal_value,
        }
    if suite.kind == "pool":
        reached = steps_to_top(run.values, np.asarray(suite.tasks.values), POOL_TOP_FRACTION)
        row["experiments_to_quantile"] = {
            "top_fraction": POOL_TOP_FRACTION,
            **stats.median_summary(reached),
            "reached": float(np.mean(reached <= steps)),
        }
    return row


# --- the benchmark -------------------------------------------------------------------------


def run_benchmark(
    agent_ids: Sequence[str],
    prior: str = "fourier",
    *,
    dims: int = 2,
    arms: int = 5,
    steps: int = 20,
    tasks: int = DEFAULT_TASKS,
    seed: int = 0,
    reward: str = "best_found",
    pool_csv: Path | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Run every agent on one suite; returns ``{"results": [row per agent], ...}``. With a
    ``console`` a progress bar is drawn on it."""
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}; rewards: {list(REWARDS)}")
    suite = build_suite(
        prior, dims=dims, arms=arms, steps=steps, tasks=tasks, seed=seed, pool_csv=pool_csv
    )
    agents = {agent_id: resolve_agent(agent_id) for agent_id in dict.fromkeys(agent_ids)}
    skipped = {}
    for agent_id, agent in list(agents.items()):
        reason = agent.unsupported_reason(suite.spaces[0])
        if reason is not None:
            skipped[agent_id] = reason
            del agents[agent_id]
    runs = {}
    with Progress(
        TextColumn("{task.description:<20}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("proposals"),
        TimeElapsedColumn(),
        console=console,
        disable=console is None,
    ) as progress:
        for agent_id, agent in agents.items():
            bar = progress.add_task(agent_id, total=suite.size * steps)
            advance = lambda n, bar=bar: progress.advance(bar, n)
            runs[agent_id] = run_agent(agent, suite, steps, seed, reward, advance)
    best_found = [run.values.max(axis=1) for run in runs.values()]
    optimum = np.max([suite.optimum, *best_found], axis=0)
    settings = {
        "prior": prior,
        "dims": suite.spaces[0].frame_dim if suite.kind != "arms" else 1,
        "arms": arms if suite.kind == "arms" else None,
        "steps": steps,
        "tasks": tasks,
        "seed": seed,
        "reward": reward,
    }
    return {
        "results": [summarize_run(a, run, suite, optimum, settings) for a, run in runs.items()],
        "skipped": [{"agent": a, "reason": r} for a, r in skipped.items()],
        "task_optima": optimum.tolist(),
        "confidence": stats.CONFIDENCE,
    }


def _interval(summary: dict[str, float], centre: str, digits: int = 4) -> str:
    return f"{summary[centre]:.{digits}f} [{summary['lo']:.{digits}f}, {summary['hi']:.{digits}f}]"


def _latency(row: dict[str, Any]) -> tuple[float, float]:
    """Median seconds per proposal and per update."""
    return row["seconds_per_proposal"]["median"], row["seconds_per_update"]["median"]


def results_table(report: dict[str, Any]) -> Table:
    """Medians / means with 99% BCa intervals; latency of a proposal and of an update (agents
    that refit their model there), and their sum as a ratio to the first agent's."""
    rows = report["results"]
    first = rows[0] if rows else {}
    title = f"{first.get('prior', '')} D={first.get('dims')} T={first.get('steps')}, " + (
        f"{first.get('tasks')} tasks, 99% BCa intervals"
    )
    table = Table(title=title)
    table.add_column("agent")
    for t in first.get("simple_regret", {}):
        table.add_column(f"simple regret @{t}", justify="right")
    table.add_column("cumulative regret", justify="right")
    if any("bayes_regret" in r for r in rows):
        table.add_column("Bayes regret ± se", justify="right")
    if any("experiments_to_quantile" in r for r in rows):
        table.add_column("steps to top 1% (reached)", justify="right")
    table.add_column("s / proposal", justify="right")
    table.add_column("s / update", justify="right")
    table.add_column(f"× {first.get('agent', '')} (both)", justify="right")
    for row in rows:
        cells = [row["agent"]]
        cells += [_interval(s, "median") for s in row["simple_regret"].values()]
        cells.append(_interval(row["cumulative_regret"], "mean", 2))
        if "bayes_regret" in row:
            cells.append(f"{row['bayes_regret']['mean']:.3f} ± {row['bayes_regret']['se']:.3f}")
        if "experiments_to_quantile" in row:
            hits = row["experiments_to_quantile"]
            cells.append(f"{_interval(hits, 'median', 1)} ({hits['reached']:.0%})")
        proposal, update = _latency(row)
        cells += [
            f"{proposal:.4f}",
            f"{update:.4f}",
            f"{(proposal + update) / sum(_latency(first)):.2f}",
        ]
        table.add_row(*cells)
    return table


def bench(
    agents: Annotated[
        str, typer.Option("--agents", help="comma-separated agent ids")
    ] = DEFAULT_AGENTS,
    prior: Annotated[
        str, typer.Option("--prior", help="fourier | gp | bandit | gridworld | pool")
    ] = "fourier",
    dims: Annotated[int, typer.Option("--dims", min=1, help="parameters D")] = 2,
    arms: Annotated[int, typer.Option("--arms", min=2, help="bandit arms K")] = 5,
    steps: Annotated[int, typer.Option("--steps", min=1, help="experiments per campaign T")] = 20,
    tasks: Annotated[
        int | None, typer.Option("--tasks", min=1, help=f"campaigns per agent [{DEFAULT_TASKS}]")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="seed of tasks, keys and noise")] = 0,
    reward: Annotated[
        str, typer.Option("--reward", help="cumulative | best_found, for agents that take it")
    ] = "best_found",
    pool: Annotated[
        Path | None, typer.Option("--pool", help="CSV pool: parameter columns, then the outcome")
    ] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    plots: Annotated[Path | None, typer.Option("--plots", help="write PNG plots here")] = None,
    quick: Annotated[
        bool, typer.Option("--quick", help=f"{QUICK_TASKS} tasks unless --tasks is given")
    ] = False,
) -> None:
    """Benchmark agents on the same tasks; rich table, JSON and plots.

    JSON: ``{"results": [{"agent", "prior", "dims", "arms", "steps", "tasks", "simple_regret":
    {"<t>": {"median", "lo", "hi"}}, "cumulative_regret": {"mean", "lo", "hi"}, "bayes_regret":
    {"mean", "se"} (Beta-Bernoulli bandits), "experiments_to_quantile" (pools),
    "seconds_per_proposal": {"median"}, "seconds_per_update": {"median"}, ...}], ...}``;
    lo/hi are 99% BCa bounds.
    """
    console = Console()
    if prior not in PRIORS:
        raise typer.BadParameter(f"must be one of {list(PRIORS)}", param_hint="--prior")
    if reward not in REWARDS:
        raise typer.BadParameter(f"must be one of {list(REWARDS)}", param_hint="--reward")
    if pool is not None and prior != "pool":
        raise typer.BadParameter("--pool needs --prior pool", param_hint="--pool")
    try:
        report = run_benchmark(
            [a.strip() for a in agents.split(",") if a.strip()],
            prior,
            dims=dims,
            arms=arms,
            steps=steps,
            tasks=tasks or (QUICK_TASKS if quick else DEFAULT_TASKS),
            seed=seed,
            reward=reward,
            pool_csv=pool,
            console=console,
        )
    except ValueError as error:
        console.print(f"[red]error:[/red] {error}")
        raise typer.Exit(2) from None
    for skipped in report["skipped"]:
        console.print(f"[yellow]skipped {skipped['agent']}:[/yellow] {skipped['reason']}")
    console.print(results_table(report))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=1))
        console.print(f"results written to {json_path}")
    if plots is not None:
        from benchmarks.plots import write_plots

        for path in write_plots(report["results"], plots):
            console.print(f"plot written to {path}")


app = typer.Typer(add_completion=False)
app.command()(bench)

if __name__ == "__main__":
    app()
