"""``rl2-gridworld``: the belief-agent network trained with recurrent PPO on the gridworld.

The source's own domain (App. 4.C.1; Ch. 2's 5 x 5 grid): a hidden goal, several episodes of
``time_limit`` steps per task, the same start each episode, reward ``1 / t`` on the goal. The
network is ``agents.networks.model.BeliefAgentNet`` with a categorical policy over the 5
moves and an LSTM reset only at task boundaries, so what it learned in episode 1 (which tiles
are empty, where the goal is) carries into episodes 2-6, as RL² requires.

One step's network input is the previous move (one-hot), its reward, and the state vector

    [position one-hot (2n), tile the last move reached one-hot (2n), t / time_limit,
     episode / episodes, task over]

The second block is what the agent saw its last move do: on reaching the goal the simulator
already returns the next episode's start (gymnax style), so without it the goal tile would
only be recoverable from two steps of history.

``play`` drives any policy with the same interface over a batch of tasks (the benchmarks run
the trained agent, the exact-belief explorer of ``agents.baselines.gridworld`` and random
moves through it), and ``episode_returns`` turns its record into per-episode returns.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from agents.belief import laplace
from agents.networks.model import (
    BeliefAgentNet,
    NetworkConfig,
    init_params,
    initial_carry,
    params_from_bytes,
    params_to_bytes,
)
from agents.training.ppo import PPOConfig, TrainState, generalized_advantages, ppo_losses
from agents.training.schedules import cosine_decay
from simulators.gridworld import MOVES, NUM_ACTIONS, GridTask, GridWorld

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "rl2-gridworld.msgpack"
HELD_OUT_SEED = 20_261_215  # evaluation tasks; training tasks derive from the training seed


@dataclass(frozen=True)
class GridConfig:
    size: int = 5
    time_limit: int = 10
    episodes: int = 6
    batch: int = 256  # tasks per PPO iteration
    epochs: int = 4  # full-batch gradient steps per rollout
    learning_rate: float = 1e-3
    weight_decay: float = 1e-6
    features: int = 64  # LSTM width
    latent_dim: int = 32
    widths: tuple[int, ...] = (64, 32)
    # Discrete moves: the entropy bonus is 30x the function environment's (Table 4.1) so the
    # policy keeps exploring while the value head is still learning where rewards are.
    ppo: PPOConfig = field(
        default_factory=lambda: PPOConfig(discount=0.99, td_lambda=0.95, entropy_scale=1e-2)
    )
    # Cosine decay of the learning rate and of the entropy bonus to ``final_fraction`` of
    # them over this many PPO iterations (0: both constant): once the goal can be found, a
    # sharper policy walks the shortest path in episodes 2-6 instead of sampling detours.
    decay_updates: int = 0
    final_fraction: float = 0.1

    def env(self) -> GridWorld:
        return GridWorld(self.size, self.time_limit, self.episodes)

    @property
    def horizon(self) -> int:
        return self.episodes * self.time_limit

    @property
    def state_dim(self) -> int:
        return 4 * self.size + 3

    def network(self) -> NetworkConfig:
        return NetworkConfig(
            action_kind="categorical",
            action_dim=NUM_ACTIONS,
            state_dim=self.state_dim,
            sequence="lstm",
            features=self.features,
            latent_dim=self.latent_dim,
            embed_widths=self.widths,
            head_widths=self.widths,
        )

    def to_json(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["ppo"] = self.ppo._asdict()
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> GridConfig:
        data = dict(data, widths=tuple(data["widths"]), ppo=PPOConfig(**data["ppo"]))
        return cls(**data)


# --- driving a policy over tasks ------------------------------------------------------------


class GridInput(NamedTuple):
    """What a policy sees before its move at one step (unbatched)."""

    prev_action: jax.Array  # int32, -1 before the first move of the task
    prev_reward: jax.Array  # float32
    position: jax.Array  # [2] int32
    arrived: jax.Array  # [2] int32 tile the previous move reached (the start at t = 0)
    t: jax.Array  # int32 steps taken in this episode
    episode: jax.Array  # int32
    over: jax.Array  # bool: the task has ended (absorbing steps)
    reset: jax.Array  # bool: first step of the task


class Decision(NamedTuple):
    action: jax.Array  # int32
    log_prob: jax.Array  # float32 behaviour log-probability (0 for non-learned policies)
    value: jax.Array  # float32 (0 for non-learned policies)


# policy(carry, inputs, key) -> (carry, decision); carries have no batch axis.
Policy = Callable[[Any, GridInput, jax.Array], tuple[Any, Decision]]


class Played(NamedTuple):
    """One task played to its end, time-major ``[T, ...]`` (batch axis first when vmapped)."""

    inputs: GridInput
    decision: Decision
    reward: jax.Array  # [T]


def play(env: GridWorld, policy: Policy, carry: Any, task: GridTask, key: jax.Array) -> Played:
    """Run ``policy`` for ``env.horizon`` steps on one task (a whole task: see the simulator)."""
    reset_key, key = jax.random.split(key)
    state, _ = env.reset(reset_key, task)
    zero = jnp.array(0, jnp.int32)

    def one_step(loop, inputs):
        state, carry, prev_action, prev_reward, arrived, over = loop
        t, step_key = inputs
        seen = GridInput(
            prev_action, prev_reward, state.position, arrived, state.t, state.episode, over, t == 0
        )
        policy_key, env_key = jax.random.split(step_key)
        carry, decision = policy(carry, seen, policy_key)
        reached = jnp.clip(state.position + MOVES[decision.action], 0, env.size - 1)
        next_state, step = env.step(env_key, state, decision.action, task)
        loop = (next_state, carry, decision.action, step.reward, reached, over | step.task_end)
        return loop, (seen, decision, step.reward)

    loop = (state, carry, jnp.array(-1, jnp.int32), jnp.array(0.0), task.start, zero > 0)
    steps = (jnp.arange(env.horizon), jax.random.split(key, env.horizon))
    _, (seen, decision, reward) = jax.lax.scan(one_step, loop, steps)
    return Played(seen, decision, reward)


def play_many(env: GridWorld, policy: Policy, carry: Any, tasks: GridTask, key) -> Played:
    """``play`` vmapped over a batch of tasks (one carry broadcast to all)."""
    keys = jax.random.split(key, jax.tree.leaves(tasks)[0].shape[0])
    return jax.vmap(lambda task, k: play(env, policy, carry, task, k))(tasks, keys)


def episode_returns(env: GridWorld, played: Played) -> jax.Array:
    """Return per episode ``[..., episodes]`` of a ``play`` record."""
    episode = jax.nn.one_hot(played.inputs.episode, env.episodes)
    live = ~played.inputs.over
    return jnp.sum(episode * (played.reward * live)[..., None], axis=-2)


# --- the learned policy ---------------------------------------------------------------------


def state_vector(config: GridConfig, seen: GridInput) -> jax.Array:
    n = config.size
    return jnp.concatenate(
        [
            jax.nn.one_hot(seen.position, n).reshape(-1),
            jax.nn.one_hot(seen.arrived, n).reshape(-1),
            jnp.stack(
                [
                    seen.t / config.time_limit,
                    seen.episode / config.episodes,
                    seen.over.astype(jnp.float32),
                ]
            ),
        ]
    ).astype(jnp.float32)


def _action_input(prev_action: jax.Array) -> jax.Array:
    return jax.nn.one_hot(prev_action, NUM_ACTIONS)  # all zeros for -1 (no move yet)


def network_policy(config: GridConfig, params: Any, greedy: bool = False) -> Policy:
    """The trained agent as a ``Policy``: one LSTM step, then the categorical head."""
    net = BeliefAgentNet(config.network())

    def policy(carry, seen: GridInput, key):
        state = state_vector(config, seen)
        carry, belief = net.apply(
            params,
            carry,
            _action_input(seen.prev_action),
            seen.prev_reward,
            state,
            seen.reset,
            method="encode_step",
        )
        logits = net.apply(params, belief.mean, state, method="policy")
        value = net.apply(params, belief.mean, state, method="value")
        action = jnp.argmax(logits) if greedy else jax.random.categorical(key, logits)
        log_prob = jax.nn.log_softmax(logits)[action]
        return carry, Decision(action.astype(jnp.int32), log_prob, value)

    return policy


# --- PPO ------------------------------------------------------------------------------------


class UpdateMetrics(NamedTuple):
    loss: jax.Array
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    task_return: jax.Array  # mean undiscounted return per task


def decay_factor(config: GridConfig) -> optax.Schedule:
    """PPO iteration -> factor on the learning rate and the entropy bonus."""
    return cosine_decay(1.0, config.decay_updates, config.final_fraction)


def optimizer(config: GridConfig) -> optax.GradientTransformation:
    """AdamW with App. 2.B.1's global-norm clipping; the optimiser counts ``epochs``
    gradient steps per PPO iteration."""
    factor = decay_factor(config)
    return optax.chain(
        optax.clip_by_global_norm(1.0),
        optax.adamw(
            lambda count: config.learning_rate * factor(count // config.epochs),
            weight_decay=config.weight_decay,
        ),
    )


def init_train_state(config: GridConfig, key: jax.Array) -> TrainState:
    params = init_params(config.network(), key)
    return TrainState(params, optimizer(config).init(params), jnp.array(0, jnp.int32))


def _task_loss(config: GridConfig, ppo: PPOConfig, params, played: Played, advantages, targets):
    """PPO loss of one task (unbatched), every hidden state recomputed by ``params``."""
    net = BeliefAgentNet(config.network())
    states = jax.vmap(lambda s: state_vector(config, s))(played.inputs)
    _, beliefs = net.apply(
        params,
        initial_carry(net.config),
        _action_input(played.inputs.prev_action),
        played.inputs.prev_reward,
        states,
        played.inputs.reset,
        method="encode",
    )
    logits = net.apply(params, beliefs.mean, states, method="policy")
    values = net.apply(params, beliefs.mean, states, method="value")
    log_probs = jax.nn.log_softmax(logits)
    log_prob = jnp.take_along_axis(log_probs, played.decision.action[:, None], axis=-1)[:, 0]
    entropy = -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)
    return ppo_losses(log_prob, played.decision.log_prob, advantages, values, targets, entropy, ppo)


def make_update(config: GridConfig):
    """One jit-compiled PPO iteration: fresh tasks, one rollout, ``epochs`` gradient steps."""
    env, opt, ppo, factor = config.env(), optimizer(config), config.ppo, decay_factor(config)
    terminal = jnp.arange(config.horizon) == config.horizon - 1

    def batch_loss(params, played, advantages, targets, ppo):
        losses = jax.vmap(lambda *a: _task_loss(config, ppo, params, *a))(
            played, advantages, targets
        )
        losses = jax.tree.map(jnp.mean, losses)
        return losses.total, losses

    def update(train: TrainState, key: jax.Array) -> tuple[TrainState, UpdateMetrics]:
        task_key, play_key = jax.random.split(key)
        tasks = jax.vmap(env.sample_task)(jax.random.split(task_key, config.batch))
        carry = initial_carry(config.network())
        played = play_many(env, network_policy(config, train.params), carry, tasks, play_key)
        gae = jax.vmap(generalized_advantages, (0, 0, None, None, None, None))
        values = played.decision.value
        advantages = gae(
            played.reward, values, terminal, jnp.zeros(()), ppo.discount, ppo.td_lambda
        )
        targets = advantages + values
        scheduled = ppo._replace(entropy_scale=ppo.entropy_scale * factor(train.step))

        def epoch(carry, _):
            params, opt_state = carry
            grads, losses = jax.grad(batch_loss, has_aux=True)(
                params, played, advantages, targets, scheduled
            )
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), losses

        (params, opt_state), losses = jax.lax.scan(
            epoch, (train.params, train.opt_state), None, length=config.epochs
        )
        losses = jax.tree.map(lambda x: x[-1], losses)
        metrics = UpdateMetrics(
            loss=losses.total,
            policy_loss=losses.policy,
            value_loss=losses.value,
            entropy=losses.entropy,
            approx_kl=losses.approx_kl,
            task_return=jnp.mean(jnp.sum(played.reward, axis=1)),
        )
        return TrainState(params, opt_state, train.step + 1), metrics

    return jax.jit(update)


# --- evaluation -----------------------------------------------------------------------------


def held_out_tasks(config: GridConfig, tasks: int, seed: int = HELD_OUT_SEED) -> GridTask:
    return jax.vmap(config.env().sample_task)(jax.random.split(jax.random.key(seed), tasks))


def evaluate_policy(
    env: GridWorld, policy: Policy, carry: Any, tasks: GridTask, key: jax.Array
) -> dict[str, np.ndarray]:
    """Per task: the return of every episode, first-episode success, return over episodes
    2..E and the oracle's return over the same episodes (the known-goal shortest path every
    episode)."""
    played = jax.jit(lambda t, k: play_many(env, policy, carry, t, k))(tasks, key)
    returns = np.asarray(episode_returns(env, played))
    oracle = np.asarray(jax.vmap(env.oracle_return)(tasks)) / env.episodes
    return {
        "episode_returns": returns,
        "oracle_episode_return": oracle,
        "first_episode_success": (returns[:, 0] > 0).astype(np.float64),
        "later_return": returns[:, 1:].sum(axis=1),
        "oracle_later_return": oracle * (env.episodes - 1),
    }


def summarise(results: dict[str, np.ndarray]) -> dict[str, float]:
    later, oracle = results["later_return"].mean(), results["oracle_later_return"].mean()
    return {
        "first_episode_success": round(float(results["first_episode_success"].mean()), 4),
        "later_return": round(float(later), 4),
        "oracle_later_return": round(float(oracle), 4),
        "later_fraction_of_oracle": round(float(later / oracle), 4),
    }


# --- the post-hoc Laplace belief (source Ch. 2, Fig. 2.2 on this grid) ----------------------


class LaplaceTrace(NamedTuple):
    """Per step of one played task ``[T]``: the belief after that step's input."""

    entropy: jax.Array  # nats of N(z_t, Lambda_t^-1)
    consecutive_kl: jax.Array  # KL(b_t || b_{t-1}); b_0 is the prior N(0, prior I)


def laplace_trace(
    config: GridConfig,
    params: Any,
    played: Played,
    variant: laplace.Variant = "markov",
    window: int = 1,
    prior_precision: float = 1.0,
) -> LaplaceTrace:
    """Replay one task's inputs through the agent and bolt ``agents.belief.laplace`` onto it:
    phi is the flattened LSTM carry, the readout the belief mean one step on from phi."""
    net = BeliefAgentNet(config.network())
    flat, unravel = ravel_pytree(initial_carry(net.config))
    states = jax.vmap(lambda s: state_vector(config, s))(played.inputs)
    inputs = jnp.concatenate(
        [_action_input(played.inputs.prev_action), played.inputs.prev_reward[:, None], states], -1
    )

    def encode(carry, u, reset):
        action, reward, state = u[:NUM_ACTIONS], u[NUM_ACTIONS], u[NUM_ACTIONS + 1 :]
        return net.apply(params, carry, action, reward, state, reset, method="encode_step")

    def readout(phi, u):
        return encode(unravel(phi), u, jnp.array(False))[1].mean

    def one_step(loop, step_inputs):
        carry, lap, previous = loop
        u, reset = step_inputs
        carry, belief = encode(carry, u, reset)
        lap_next = laplace.update(readout, lap, ravel_pytree(carry)[0], u, variant)
        current = laplace.GaussianBelief(belief.mean, lap_next.precision)
        before = laplace.GaussianBelief(previous, lap.precision)
        diagnostics = (laplace.entropy(current), laplace.kl_divergence(current, before))
        return (carry, lap_next, belief.mean), diagnostics

    lap = laplace.init(window, inputs.shape[-1], config.latent_dim, prior_precision)
    start = (unravel(flat), lap, jnp.zeros((config.latent_dim,)))
    _, (entropy, kl) = jax.lax.scan(one_step, start, (inputs, played.inputs.reset))
    return LaplaceTrace(entropy, kl)


# --- checkpoints ----------------------------------------------------------------------------


def save_checkpoint(path: Path, config: GridConfig, params: Any, card: dict[str, Any]) -> None:
    """``path``: network config and parameters (msgpack); the model card, with the training
    config that rebuilds the agent, beside it as JSON."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(params_to_bytes(config.network(), params))
    path.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")


def load_checkpoint(path: Path = CHECKPOINT) -> tuple[GridConfig, Any]:
    """Inverse of ``save_checkpoint``; needs no network access."""
    card = json.loads(Path(path).with_suffix(".json").read_text())
    _, params = params_from_bytes(Path(path).read_bytes())
    return GridConfig.from_json(card["hyperparameters"]), params


# --- training entry point -------------------------------------------------------------------


def train_gridworld(
    config: GridConfig,
    *,
    seed: int = 0,
    updates: int = 2000,
    max_minutes: float | None = None,
    eval_every: int = 25,
    eval_tasks: int = 256,
    checkpoint: Path | None = CHECKPOINT,
    command: str = "",
    progress: bool = True,
) -> tuple[Any, dict[str, Any]]:
    """Train for ``updates`` PPO iterations (or ``max_minutes``); every ``eval_every`` the
    held-out success and return against the oracle. Writes the checkpoint and model card."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    env = config.env()
    key, init_key = jax.random.split(jax.random.key(seed))
    train = init_train_state(config, init_key)
    update = make_update(config)
    tasks = held_out_tasks(config, eval_tasks)
    carry = initial_carry(config.network())
    steps_per_update = config.batch * config.horizon
    history: list[dict[str, Any]] = []
    start = time.monotonic()

    def run_eval(done: int, metrics: UpdateMetrics | None) -> dict[str, Any]:
        policy = network_policy(config, train.params)
        results = evaluate_policy(env, policy, carry, tasks, jax.random.key(HELD_OUT_SEED + 1))
        entry = {
            "update": done,
            "env_steps": done * steps_per_update,
            "wall_s": round(time.monotonic() - start, 1),
            **summarise(results),
        }
        if metrics is not None:
            entry["train"] = {k: round(float(v), 5) for k, v in metrics._asdict().items()}
        history.append(entry)
        return entry

    columns = (
        TextColumn("[bold]rl2-gridworld"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    last_eval, metrics, done = run_eval(0, None), None, 0
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("train", total=updates, info="compiling")
        for done in range(1, updates + 1):
            key, step_key = jax.random.split(key)
            train, metrics = update(train, step_key)
            metrics = jax.device_get(metrics)
            elapsed = time.monotonic() - start
            out_of_time = max_minutes is not None and elapsed > 60 * max_minutes
            if done % eval_every == 0 or done == updates or out_of_time:
                last_eval = run_eval(done, metrics)
                bar.console.print(json.dumps({k: v for k, v in last_eval.items() if k != "train"}))
            bar.update(
                task,
                completed=done,
                info=(
                    f"{done * steps_per_update / elapsed:,.0f} env steps/s  "
                    f"pi {metrics.policy_loss:.3f}  v {metrics.value_loss:.4f}  "
                    f"H {metrics.entropy:.2f}  return {metrics.task_return:.3f}  "
                    f"held-out success@1 {last_eval['first_episode_success']:.3f}  "
                    f"later/oracle {last_eval['later_fraction_of_oracle']:.3f}"
                ),
            )
            if out_of_time:
                break
    card = {
        "agent": "rl2-gridworld",
        "command": command,
        "seed": seed,
        "prior": {
            "gridworld": {
                "size": config.size,
                "time_limit": config.time_limit,
                "episodes": config.episodes,
            }
        },
        "hyperparameters": config.to_json(),
        "network": config.network().to_json(),
        "updates": done,
        "env_steps": done * steps_per_update,
        "wall_time_s": round(time.monotonic() - start, 1),
        "held_out": {"seed": HELD_OUT_SEED, "tasks": eval_tasks, **last_eval},
        "learning_curve": history,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()} {jax.default_backend()} x{jax.device_count()}",
    }
    if checkpoint is not None:
        save_checkpoint(Path(checkpoint), config, train.params, card)
    return train.params, card


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m agents.training.gridworld [--updates N] [--minutes M] [--seed S] ...``"""
    import argparse
    import sys

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--minutes", type=float, default=None)
    parser.add_argument("--batch", type=int, default=GridConfig.batch)
    parser.add_argument("--learning-rate", type=float, default=GridConfig.learning_rate)
    parser.add_argument(
        "--decay",
        action="store_true",
        help="cosine-decay the learning rate and entropy bonus to a tenth over --updates",
    )
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=CHECKPOINT)
    args = parser.parse_args(argv)
    config = GridConfig(
        batch=args.batch,
        learning_rate=args.learning_rate,
        decay_updates=args.updates if args.decay else 0,
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    _, card = train_gridworld(
        config,
        seed=args.seed,
        updates=args.updates,
        max_minutes=args.minutes,
        eval_every=args.eval_every,
        checkpoint=args.out,
        command=" ".join(["python -m agents.training.gridworld", *argv]),
    )
    print(json.dumps({"wall_time_s": card["wall_time_s"], "held_out": card["held_out"]}, indent=2))


if __name__ == "__main__":
    main()
