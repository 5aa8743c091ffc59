"""Planner benchmark: SMC, TRT-SMC and belief-SMC against Gumbel MuZero (mctx).

    python benchmarks/planner.py [--quick] --json PATH

Every planner plans in the 5 x 5 gridworld with the true model and the same networks, the
size of ALGORITHMS.md section 6 (MLP 128-64-32 with leaky-ReLU + LayerNorm, belief dim 32,
B = 30 atoms), randomly initialised with zero output layers: the prior is uniform and
V = 0, so the quality figure measures the search, not the networks. Belief-SMC plans with a
random-init belief network (hidden goal, reward head), so its quality figure is not
comparable. Each timed call plans from one root: a fresh random task, the agent on its
start tile. Quality: the fraction of those roots where the chosen first move shortens the
distance to the goal (a uniform policy scores about 0.3). Budgets 16, 64, 256 with K = m.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mctx
import numpy as np
from rich.console import Console
from rich.table import Table

if __name__ == "__main__":
    # Run as a script, this folder heads sys.path and benchmarks/simulators.py would hide
    # the ``simulators`` package: the repository root goes there instead.
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from agents.planning.belief_smc import BeliefModel, belief_config, belief_smc_policy
from agents.planning.model import Model, categorical_prior, network_model
from agents.planning.smc import action_probs, bootstrap_config, smc_policy, trt_config
from simulators.gridworld import MOVES, NUM_ACTIONS, GridState, GridWorld

GRID = GridWorld(size=5, time_limit=10, episodes=1)
HIDDEN = (128, 64, 32)
BELIEF_DIM = 30 + 2  # 32
NUM_ATOMS = 30
TEMPERATURE = 0.1


# --- networks (section 6 sizes, random init) -------------------------------------------


def init_mlp(key, sizes, zero_last=False):
    layers = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        key, sub = jax.random.split(key)
        scale = 0.0 if zero_last and i == len(sizes) - 2 else 1 / np.sqrt(fan_in)
        layers.append((scale * jax.random.normal(sub, (fan_in, fan_out)), jnp.zeros(fan_out)))
    return layers


def apply_mlp(layers, x):
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = jax.nn.leaky_relu(x)
            x = (x - x.mean()) / jnp.sqrt(x.var() + 1e-5)  # LayerNorm without scale/shift
    return x


def observe(state: GridState) -> jax.Array:
    return jax.nn.one_hot(state.position, GRID.size).reshape(-1)


class Networks(NamedTuple):
    torso: list
    policy: list
    value: list


def init_networks(key) -> Networks:
    k1, k2, k3 = jax.random.split(key, 3)
    return Networks(
        init_mlp(k1, (2 * GRID.size, *HIDDEN)),
        init_mlp(k2, (HIDDEN[-1], NUM_ACTIONS), zero_last=True),
        init_mlp(k3, (HIDDEN[-1], 1), zero_last=True),
    )


def prior_and_value(nets: Networks, state: GridState):
    embedding = apply_mlp(nets.torso, observe(state))
    return apply_mlp(nets.policy, embedding), apply_mlp(nets.value, embedding)[0]


# --- the model every planner shares: params = (networks, task) ------------------------


def true_step(params, key, state, action):
    next_state, timestep = GRID.step(key, state, action, params[1])
    return next_state, timestep.reward, timestep.episode_end


def network_logits(params, state):
    return prior_and_value(params[0], state)[0]


def network_value(params, state):
    return prior_and_value(params[0], state)[1]


MODEL: Model = network_model(*categorical_prior(network_logits), network_value, true_step)


def mcts_act(num_simulations: int) -> Callable:
    def recurrent_fn(params, key, action, embedding):
        keys = jax.random.split(key, action.shape[0])
        next_state, reward, end = jax.vmap(true_step, (None, 0, 0, 0))(
            params, keys, embedding, action
        )
        logits, value = jax.vmap(prior_and_value, (None, 0))(params[0], next_state)
        discount = 1.0 - end.astype(jnp.float32)
        output = mctx.RecurrentFnOutput(
            reward=reward, discount=discount, prior_logits=logits, value=value
        )
        return output, next_state

    @jax.jit
    def act(params, key, states):
        logits, value = jax.vmap(prior_and_value, (None, 0))(params[0], states)
        root = mctx.RootFnOutput(prior_logits=logits, value=value, embedding=states)
        out = mctx.gumbel_muzero_policy(params, key, root, recurrent_fn, num_simulations)
        return out.action

    return act


def smc_act(config) -> Callable:
    @jax.jit
    def act(params, key, states):
        out = smc_policy(params, key, states, model=MODEL, config=config)
        return jnp.argmax(action_probs(out.root_actions, out.root_probs, NUM_ACTIONS), -1)

    return act


# --- belief-SMC: a random-init belief network over the hidden goal --------------------


class BeliefNets(NamedTuple):
    update: list  # (phi, action, outcome, observation) -> delta phi
    heads: list  # (latent, observation) -> policy logits, value, reward logits


def init_belief_nets(key) -> BeliefNets:
    k1, k2 = jax.random.split(key)
    update_in = 2 * BELIEF_DIM + NUM_ACTIONS + 1 + 2 * GRID.size
    head_out = 2 * NUM_ACTIONS + 1
    return BeliefNets(
        init_mlp(k1, (update_in, *HIDDEN, 2 * BELIEF_DIM)),
        init_mlp(k2, (BELIEF_DIM + 2 * GRID.size, *HIDDEN, head_out)),
    )


def heads(nets: BeliefNets, state, latent):
    out = apply_mlp(nets.heads, jnp.concatenate([latent, observe(state)]))
    return out[:NUM_ACTIONS], out[NUM_ACTIONS], out[NUM_ACTIONS + 1 :]


def belief_update(nets, phi, state, action, outcome):
    inputs = jnp.concatenate(
        [phi, jax.nn.one_hot(action, NUM_ACTIONS), outcome[None], observe(state)]
    )
    return phi + 0.1 * jnp.tanh(apply_mlp(nets.update, inputs))


def split_phi(phi):
    return phi[:BELIEF_DIM], phi[BELIEF_DIM:]


def sample_latent(nets, key, phi, num):
    mean, log_std = split_phi(phi)
    return mean + jnp.exp(log_std) * jax.random.normal(key, (num, BELIEF_DIM))


def log_density(nets, phi, latent):
    mean, log_std = split_phi(phi)
    return jnp.sum(jax.scipy.stats.norm.logpdf(latent, mean, jnp.exp(log_std)))


def goal_probability(nets, state, action, latent):
    return jax.nn.sigmoid(heads(nets, state, latent)[2][action])


def belief_transition(nets, state, action, outcome):
    position = jnp.clip(state.position + MOVES[action], 0, GRID.size - 1)
    t = state.t + 1
    return GridState(position, t, state.episode), (outcome > 0.5) | (t >= GRID.time_limit)


def log_likelihood(nets, state, action, outcome, latent):
    p = goal_probability(nets, state, action, latent)
    return outcome * jnp.log(p) + (1 - outcome) * jnp.log1p(-p)


def reward_mean(nets, state, action, latent):
    return goal_probability(nets, state, action, latent) / (state.t + 1)


BELIEF_MODEL = BeliefModel(
    update=belief_update,
    sample_latent=sample_latent,
    log_density=log_density,
    sample_observation=lambda nets, key, state, action, latent: jax.random.bernoulli(
        key, goal_probability(nets, state, action, latent)
    ).astype(jnp.float32),
    observation_mean=goal_probability,
    log_likelihood=log_likelihood,
    transition=belief_transition,
    reward_mean=reward_mean,
    sample_actions=lambda nets, key, state, latent, num: jax.random.categorical(
        key, heads(nets, state, latent)[0], shape=(num,)
    ),
    log_prior=lambda nets, state, latent, action: jax.nn.log_softmax(heads(nets, state, latent)[0])[
        action
    ],
    q_value=lambda nets, state, latent, action: reward_mean(nets, state, action, latent),
    value=lambda nets, state, latent: heads(nets, state, latent)[1],
)


def belief_act(config, num_nested: int) -> Callable:
    @jax.jit
    def act(params, key, states):
        nets, _ = params
        phi = jnp.concatenate([jnp.zeros(BELIEF_DIM), jnp.full(BELIEF_DIM, -1.0)])
        phis = jnp.broadcast_to(phi, (states.t.shape[0], 2 * BELIEF_DIM))
        out = belief_smc_policy(
            nets,
            key,
            states,
            phis,
            belief_model=BELIEF_MODEL,
            config=config,
            num_nested=num_nested,
        )
        return jnp.argmax(action_probs(out.root_actions, out.root_probs, NUM_ACTIONS), -1)

    return act


# --- measurement ------------------------------------------------------------------------


def shortens_distance(task, state, action) -> bool:
    moved = np.clip(np.asarray(state.position) + np.asarray(MOVES[action]), 0, GRID.size - 1)
    before = np.abs(np.asarray(task.goal) - np.asarray(state.position)).sum()
    return bool(np.abs(np.asarray(task.goal) - moved).sum() < before)


def measure(act: Callable, params_of: Callable, calls: int, seed: int) -> dict:
    """Compile on the first call, then time ``calls`` warm single-root calls."""
    keys = jax.random.split(jax.random.key(seed), calls + 1)
    tasks = jax.vmap(GRID.sample_task)(keys)
    timings, good = [], []
    compile_s = 0.0
    for i in range(calls + 1):
        task = jax.tree.map(lambda x, i=i: x[i], tasks)
        state, _ = GRID.reset(keys[i], task)
        states = jax.tree.map(lambda x: x[None], state)
        start = time.perf_counter()
        action = jax.block_until_ready(act(params_of(task), keys[i], states))
        elapsed = time.perf_counter() - start
        if i == 0:
            compile_s = elapsed
            continue
        timings.append(elapsed * 1e3)
        good.append(shortens_distance(task, state, int(action[0])))
    return {
        "p50_ms": float(np.percentile(timings, 50)),
        "p90_ms": float(np.percentile(timings, 90)),
        "compile_s": compile_s,
        "quality": float(np.mean(good)),
    }


def degeneracy_rows(particles: int, seeds: int, num_actions: int = 4) -> list[dict]:
    """KL(root estimate || prior) by depth on a zero-reward model (source Fig. 3.1). A
    depth-16 search stopped after m steps is a depth-m search, so one run gives all depths."""

    def stay(params, key, state, action):
        return state, jnp.float32(0.0), jnp.bool_(False)

    uniform = categorical_prior(lambda params, state: jnp.zeros(num_actions))
    model = network_model(*uniform, lambda params, state: jnp.float32(0.0), stay)
    depths = (1, 2, 4, 8, 16)
    config = bootstrap_config(particles, max(depths))
    out = smc_policy(None, jax.random.key(7), jnp.zeros(seeds), model=model, config=config)
    rows = []
    for estimator, probs in zip(("dirac", "message-passing"), out.probs_by_depth, strict=True):
        for depth in depths:
            p = action_probs(out.root_actions, probs[:, depth - 1], num_actions)
            kl = jnp.sum(jnp.where(p > 0, p * jnp.log(p * num_actions), 0.0), -1).mean()
            rows.append({"estimator": estimator, "depth": depth, "kl": float(kl)})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls and seeds")
    parser.add_argument("--json", required=True, help="where to write the results")
    args = parser.parse_args()
    calls = 50 if args.quick else 200
    nets = init_networks(jax.random.key(0))
    belief_nets = init_belief_nets(jax.random.key(1))

    planners = {
        "smc": lambda k, m: (smc_act(bootstrap_config(k, m, temperature=TEMPERATURE)), nets),
        "trt-smc": lambda k, m: (
            smc_act(trt_config(k, m, temperature=TEMPERATURE, num_atoms=NUM_ATOMS)),
            nets,
        ),
        "belief-smc": lambda k, m: (
            belief_act(belief_config(k, m, temperature=TEMPERATURE, num_atoms=NUM_ATOMS), 4),
            belief_nets,
        ),
        "gumbel-mcts": lambda k, m: (mcts_act(k * m), nets),
    }
    console = Console()
    timing = []
    for k in (4, 8, 16):
        for name, build in planners.items():
            act, net_params = build(k, k)
            row = measure(act, lambda task, p=net_params: (p, task), calls, seed=k)
            timing.append(
                {
                    "planner": name,
                    "particles": None if name == "gumbel-mcts" else k,
                    "depth": None if name == "gumbel-mcts" else k,
                    "budget": k * k,
                    "p50_ms": row["p50_ms"],
                    "p90_ms": row["p90_ms"],
                    "compile_s": row["compile_s"],
                    "quality": row["quality"],
                    "quality_name": "shortest_path_move_rate"
                    + (" (random belief net)" if name == "belief-smc" else ""),
                }
            )
            console.log(timing[-1])

    degeneracy = degeneracy_rows(16, 64 if args.quick else 256)
    with open(args.json, "w") as f:
        json.dump({"timing": timing, "degeneracy": degeneracy}, f, indent=2)
    print_tables(console, timing, degeneracy)


def print_tables(console: Console, timing: list[dict], degeneracy: list[dict]) -> None:
    table = Table(title="planner timing (one root per call, this machine)")
    for column in (
        "planner",
        "K",
        "m",
        "budget",
        "p50 ms",
        "p90 ms",
        "compile s",
        "quality",
        "p50 / mcts",
    ):
        table.add_column(column, justify="right")
    mcts = {r["budget"]: r["p50_ms"] for r in timing if r["planner"] == "gumbel-mcts"}
    for r in timing:
        table.add_row(
            r["planner"],
            str(r["particles"] or "-"),
            str(r["depth"] or "-"),
            str(r["budget"]),
            f"{r['p50_ms']:.2f}",
            f"{r['p90_ms']:.2f}",
            f"{r['compile_s']:.1f}",
            f"{r['quality']:.2f}",
            f"{r['p50_ms'] / mcts[r['budget']]:.2f}",
        )
    console.print(table)

    versus = Table(title="quality versus time: TRT-SMC and Gumbel MCTS (shortest-path move rate)")
    for column in ("budget", "trt-smc p50 ms", "trt-smc quality", "mcts p50 ms", "mcts quality"):
        versus.add_column(column, justify="right")
    by = {(r["planner"], r["budget"]): r for r in timing}
    for budget in sorted(mcts):
        trt, tree = by[("trt-smc", budget)], by[("gumbel-mcts", budget)]
        versus.add_row(
            str(budget),
            f"{trt['p50_ms']:.2f}",
            f"{trt['quality']:.2f}",
            f"{tree['p50_ms']:.2f}",
            f"{tree['quality']:.2f}",
        )
    console.print(versus)

    degenerate = Table(title="path degeneracy: KL(root estimate || prior), zero reward, K = 16")
    for column in ("depth", "dirac", "message-passing"):
        degenerate.add_column(column, justify="right")
    for depth in sorted({r["depth"] for r in degeneracy}):
        kls = {r["estimator"]: r["kl"] for r in degeneracy if r["depth"] == depth}
        degenerate.add_row(str(depth), f"{kls['dirac']:.3f}", f"{kls['message-passing']:.3f}")
    console.print(degenerate)


if __name__ == "__main__":
    main()
