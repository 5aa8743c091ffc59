"""RL² (Duan et al. 2016): the belief-agent network trained end to end with recurrent PPO.

The network is the one VariBAsED uses (``agents.networks.model``): embeddings, an S5 (or
LSTM) sequence model reset at task boundaries, a Gaussian belief head, policy / value /
outcome heads. RL² keeps a *point estimate*: the policy and value read the belief mean, so
the belief is just a learned summary of the campaign so far (source Ch. 2). Its log-std and
the outcome head are the VRNN baseline head (``agents.belief.vrnn``), trained beside PPO
with an ELBO on the observed outcomes; the outcome head gives the hosted agent a predictive
at query points and fantasised outcomes for batches. The post-hoc Laplace belief
(``agents.belief.laplace``) needs no training at all.

Campaigns are continuous function optimisation on ``[0, 1]^D`` in the shared frame of
``agents.training.tasks`` (the one VariBAsED uses): the ``fourier`` and ``gp`` priors, D padded
to ``D_max`` with a mask, standardised outcomes, the state ``[t/T, best, mode, mask]``. One
batch holds the same number of tasks from every (prior, D) group, each task in a reward mode
(``cumulative`` or ``best_found``, ALGORITHMS.md section 1) drawn at random when both are
trained, so one jit-compiled update serves the whole mixture.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from agents.belief import vrnn
from agents.networks import heads
from agents.networks.model import BeliefAgentNet, NetworkConfig, init_params, initial_carry
from agents.training.ppo import PPOConfig, TrainState, generalized_advantages, ppo_losses
from agents.training.tasks import (
    RewardMode,
    TaskFamily,
    advance,
    continuous_family,
    family_from_json,
    feature_vector,
    initial_features,
    reward_for,
    standardise,
)

CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


@dataclass(frozen=True)
class RL2Config:
    priors: tuple[str, ...] = ("fourier", "gp")
    dims: tuple[int, ...] = (1, 2, 3, 4)
    horizon: int = 20
    reward_modes: tuple[RewardMode, ...] = ("best_found", "cumulative")
    envs_per_group: int = 16  # batch = len(priors) * len(dims) * envs_per_group
    epochs: int = 4  # full-batch gradient steps per rollout (no minibatches: Table 2.1)
    # AdamW with App. 2.B.1's weight decay and clipping; its lr 1e-3 moved the policy by
    # KL ~0.3 per iteration here, so a third of it.
    learning_rate: float = 3e-4
    weight_decay: float = 1e-6
    belief_weight: float = 1.0  # c_b: weight of the VRNN ELBO beside the PPO loss
    kl_weight: float = vrnn.KL_WEIGHT
    sequence: Literal["s5", "lstm"] = "s5"
    features: int = 64
    num_layers: int = 4
    latent_dim: int = 32
    widths: tuple[int, ...] = (128, 64, 32)  # every embedding and head MLP (App. 4.C.4)
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def family(self) -> TaskFamily:
        return continuous_family(self.priors, self.dims, self.horizon, self.reward_modes)

    def batch_size(self, family: TaskFamily) -> int:
        return len(family.groups) * self.envs_per_group

    def network(self, family: TaskFamily) -> NetworkConfig:
        return NetworkConfig(
            action_kind="box",
            action_dim=family.action_dim,
            state_dim=family.state_dim,
            sequence=self.sequence,
            features=self.features,
            num_layers=self.num_layers,
            latent_dim=self.latent_dim,
            embed_widths=self.widths,
            head_widths=self.widths,
        )

    def to_json(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["ppo"] = self.ppo._asdict()
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RL2Config:
        data = dict(data)
        for name in ("priors", "dims", "reward_modes", "widths"):
            if name in data:  # cards older than a field keep its default
                data[name] = tuple(data[name])
        data["ppo"] = PPOConfig(**data["ppo"])
        return cls(**data)


# --- the policy's distribution over the padded box -------------------------------------------


def masked_log_prob(dist: heads.Gaussian, pre_tanh: jax.Array, mask: jax.Array) -> jax.Array:
    """Log-density of the pre-tanh action: the tanh Jacobian cancels in the PPO ratio."""
    return jnp.sum(heads.gaussian_log_prob(dist, pre_tanh) * mask, axis=-1)


def masked_entropy(dist: heads.Gaussian, mask: jax.Array) -> jax.Array:
    """Exact entropy of the base Gaussian over the active dims (source: exact entropy)."""
    per_dim = dist.log_std + 0.5 * (1.0 + np.log(2.0 * np.pi))
    return jnp.sum(per_dim * mask, axis=-1)


# --- rollouts -------------------------------------------------------------------------------


class Trajectory(NamedTuple):
    """One batch of campaigns, batch-major ``[B, T, ...]``; step t's network input is the
    previous action/outcome and the current state (zeros and ``reset`` at t = 0)."""

    prev_action: jax.Array  # [B, T, D_max]
    prev_outcome: jax.Array  # [B, T] standardised
    state: jax.Array  # [B, T, S] feature vector of the state before acting
    pre_tanh: jax.Array  # [B, T, D_max] sampled pre-tanh action
    action: jax.Array  # [B, T, D_max] unit-cube action (padded dims 0)
    log_prob: jax.Array  # [B, T] behaviour log-density of pre_tanh
    value: jax.Array  # [B, T] behaviour values
    reward: jax.Array  # [B, T] in standardised units
    outcome: jax.Array  # [B, T] observed y, standardised
    true_value: jax.Array  # [B, T] noise-free raw f(x) (for regret)
    mask: jax.Array  # [B, D_max]


class Campaigns(NamedTuple):
    """A batch of tasks (one pytree per group) and the reward mode of each (1 = best_found)."""

    tasks: tuple[Any, ...]
    best_found: jax.Array  # [B] float32


def sample_campaigns(family: TaskFamily, key: jax.Array, per_group: int) -> Campaigns:
    k_tasks, k_modes = jax.random.split(key)
    keys = jax.random.split(k_tasks, len(family.groups))
    tasks = tuple(
        jax.vmap(g.env.sample_task)(jax.random.split(k, per_group))
        for g, k in zip(family.groups, keys, strict=True)
    )
    batch = per_group * len(family.groups)
    if len(family.reward_modes) == 1:
        best_found = jnp.full((batch,), float(family.reward_modes[0] == "best_found"))
    else:
        best_found = jax.random.bernoulli(k_modes, 0.5, (batch,)).astype(jnp.float32)
    return Campaigns(tasks, best_found)


def rollout(
    config: RL2Config, family: TaskFamily, params: Any, key: jax.Array, campaigns: Campaigns
) -> Trajectory:
    """Run the policy on every task for one campaign of ``horizon`` steps."""
    net = BeliefAgentNet(config.network(family))
    per_group = jax.tree.leaves(campaigns.tasks[0])[0].shape[0]
    batch = per_group * len(family.groups)
    features = jax.tree.map(
        lambda *x: jnp.concatenate(x),
        *[
            jax.vmap(lambda b, g=g: initial_features(g.mask(family.action_dim), b))(
                campaigns.best_found[i * per_group : (i + 1) * per_group]
            )
            for i, g in enumerate(family.groups)
        ],
    )
    carry = jax.tree.map(
        lambda c: jnp.broadcast_to(c, (batch, *c.shape)), initial_carry(net.config)
    )
    encode = jax.vmap(lambda c, a, y, s, r: net.apply(params, c, a, y, s, r, method="encode_step"))

    def act(latent, state):
        return net.apply(params, latent, state, method="policy"), net.apply(
            params, latent, state, method="value"
        )

    reset_keys = jax.random.split(jax.random.fold_in(key, 1), len(family.groups))
    env_states = [
        jax.vmap(g.env.reset)(jax.random.split(k, per_group), task)[0]
        for g, task, k in zip(family.groups, campaigns.tasks, reset_keys, strict=True)
    ]
    to_vector = jax.vmap(lambda f: feature_vector(f, family))

    def one_step(loop, inputs):
        carry, features, prev_action, prev_outcome = loop
        t, step_key = inputs
        state = to_vector(features)
        carry, belief = encode(carry, prev_action, prev_outcome, state, jnp.full((batch,), t == 0))
        dist, value = jax.vmap(act)(belief.mean, state)
        k_act, k_env = jax.random.split(step_key)
        pre_tanh = heads.gaussian_sample(k_act, dist)
        action = 0.5 * (jnp.tanh(pre_tanh) + 1.0) * features.mask
        outcome, true_value = [], []
        env_keys = jax.random.split(k_env, len(family.groups))
        groups = zip(family.groups, campaigns.tasks, env_states, env_keys, strict=True)
        for i, (group, task, env_state, env_key) in enumerate(groups):
            x = jax.vmap(group.env_action)(action[i * per_group : (i + 1) * per_group])
            keys = jax.random.split(env_key, per_group)
            _, ts = jax.vmap(group.env.step)(keys, env_state, x, task)
            outcome.append(standardise(group, ts.observation[:, 0]))
            true_value.append(ts.reward)
        outcome, true_value = jnp.concatenate(outcome), jnp.concatenate(true_value)
        r = jax.vmap(reward_for)(features, outcome)
        record = (prev_action, prev_outcome, state, pre_tanh, action)
        record += (masked_log_prob(dist, pre_tanh, features.mask), value, r, outcome, true_value)
        return (carry, jax.vmap(advance)(features, action, outcome), action, outcome), record

    loop = (carry, features, jnp.zeros((batch, family.action_dim)), jnp.zeros((batch,)))
    steps = (jnp.arange(family.horizon), jax.random.split(key, family.horizon))
    _, record = jax.lax.scan(one_step, loop, steps)
    return Trajectory(*jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), record), mask=features.mask)


# --- the update -----------------------------------------------------------------------------


class UpdateMetrics(NamedTuple):
    loss: jax.Array
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array
    negative_elbo: jax.Array
    belief_kl: jax.Array
    episode_return: jax.Array  # undiscounted, unscaled reward per campaign
    best_found: jax.Array  # best standardised outcome found per campaign


def optimizer(config: RL2Config) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip(5.0),
        optax.clip_by_global_norm(1.0),
        optax.adamw(config.learning_rate, weight_decay=config.weight_decay),
    )


def init_train_state(config: RL2Config, family: TaskFamily, key: jax.Array) -> TrainState:
    params = init_params(config.network(family), key)
    return TrainState(params, optimizer(config).init(params), jnp.array(0, jnp.int32))


def _sequence_loss(config, family, params, traj: Trajectory, advantages, targets, key):
    """PPO + c_b * (-ELBO) for one campaign (unbatched ``[T, ...]``)."""
    net = BeliefAgentNet(config.network(family))
    resets = jnp.arange(family.horizon) == 0
    _, beliefs = net.apply(
        params,
        initial_carry(net.config),
        traj.prev_action,
        traj.prev_outcome,
        traj.state,
        resets,
        method="encode",
    )
    dist = net.apply(params, beliefs.mean, traj.state, method="policy")
    values = net.apply(params, beliefs.mean, traj.state, method="value")
    mask = traj.mask[None]
    log_prob = masked_log_prob(dist, traj.pre_tanh, mask)
    losses = ppo_losses(
        log_prob, traj.log_prob, advantages, values, targets, masked_entropy(dist, mask), config.ppo
    )
    latent = heads.gaussian_sample(key, beliefs)
    predictive = net.apply(params, latent, traj.state, traj.action, method="outcome")
    log_likelihood = heads.gaussian_log_prob(predictive, traj.outcome)
    nelbo, belief_kl = vrnn.negative_elbo(log_likelihood, beliefs, config.kl_weight)
    return losses.total + config.belief_weight * nelbo, (losses, nelbo, belief_kl)


def make_update(config: RL2Config, family: TaskFamily):
    """One jit-compiled PPO iteration: a fresh batch of tasks, one rollout, ``epochs``
    full-batch gradient steps with every hidden state recomputed by the current network."""
    opt = optimizer(config)
    ppo = config.ppo
    terminal = jnp.arange(family.horizon) == family.horizon - 1  # one campaign per rollout

    def batch_loss(params, traj, advantages, targets, key):
        keys = jax.random.split(key, traj.reward.shape[0])
        loss_fn = jax.vmap(lambda *a: _sequence_loss(config, family, params, *a))
        total, aux = loss_fn(traj, advantages, targets, keys)
        return jnp.mean(total), jax.tree.map(jnp.mean, aux)

    def update(train: TrainState, key: jax.Array) -> tuple[TrainState, UpdateMetrics]:
        k_tasks, k_roll, k_loss = jax.random.split(key, 3)
        campaigns = sample_campaigns(family, k_tasks, config.envs_per_group)
        traj = rollout(config, family, train.params, k_roll, campaigns)
        gae = jax.vmap(generalized_advantages, (0, 0, None, None, None, None))
        scaled = ppo.reward_scale * traj.reward
        advantages = gae(scaled, traj.value, terminal, jnp.zeros(()), ppo.discount, ppo.td_lambda)
        targets = advantages + traj.value

        def epoch(carry, epoch_key):
            params, opt_state = carry
            grads, aux = jax.grad(batch_loss, has_aux=True)(
                params, traj, advantages, targets, epoch_key
            )
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), aux

        (params, opt_state), aux = jax.lax.scan(
            epoch, (train.params, train.opt_state), jax.random.split(k_loss, config.epochs)
        )
        losses, nelbo, belief_kl = jax.tree.map(lambda x: x[-1], aux)
        metrics = UpdateMetrics(
            loss=losses.total,
            policy_loss=losses.policy,
            value_loss=losses.value,
            entropy=losses.entropy,
            approx_kl=losses.approx_kl,
            clip_fraction=losses.clip_fraction,
            negative_elbo=nelbo,
            belief_kl=belief_kl,
            episode_return=jnp.mean(jnp.sum(traj.reward, axis=1)),
            best_found=jnp.mean(jnp.max(traj.outcome, axis=1)),
        )
        return TrainState(params, opt_state, train.step + 1), metrics

    return jax.jit(update)


# --- held-out evaluation --------------------------------------------------------------------


class HeldOut(NamedTuple):
    campaigns: Campaigns
    optimum: jax.Array  # [B] per-task optimal raw value, groups concatenated


def held_out_campaigns(family: TaskFamily, seed: int, per_group: int) -> HeldOut:
    """Tasks from a seed never used in training, with their optima (computed once)."""
    campaigns = sample_campaigns(family, jax.random.key(seed), per_group)
    optima = [
        jax.jit(jax.vmap(g.best_outcome))(task)
        for g, task in zip(family.groups, campaigns.tasks, strict=True)
    ]
    return HeldOut(campaigns, jnp.concatenate(optima))


def make_evaluate(config: RL2Config, family: TaskFamily):
    @jax.jit
    def evaluate(params, key, held_out: HeldOut) -> jax.Array:
        """Simple regret [B, T] (raw units) of the best noise-free value after each step."""
        traj = rollout(config, family, params, key, held_out.campaigns)
        best = jax.lax.cummax(traj.true_value, axis=1)
        return held_out.optimum[:, None] - best

    return evaluate


def regret_summary(family: TaskFamily, regret: np.ndarray, per_group: int) -> dict[str, Any]:
    """Mean simple regret at steps 5/10/T, overall and per (prior, D) group."""
    at = sorted({min(5, family.horizon), min(10, family.horizon), family.horizon})
    summary: dict[str, Any] = {f"simple_regret@{t}": float(regret[:, t - 1].mean()) for t in at}
    for i, g in enumerate(family.groups):
        rows = regret[i * per_group : (i + 1) * per_group]
        summary[f"{g.prior}/D={g.size}"] = {
            f"simple_regret@{t}": float(rows[:, t - 1].mean()) for t in at
        }
    return summary


# --- checkpoints ----------------------------------------------------------------------------


class RL2Checkpoint(NamedTuple):
    config: RL2Config
    family: TaskFamily
    params: Any


def save_checkpoint(path: Path, checkpoint: RL2Checkpoint, card: dict[str, Any]) -> None:
    """``path`` (msgpack: config, task frame, parameters) and its model card beside it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "config": json.dumps(checkpoint.config.to_json()),
        "family": json.dumps(checkpoint.family.to_json()),
        "params": flax.serialization.to_state_dict(checkpoint.params),
    }
    path.write_bytes(flax.serialization.msgpack_serialize(state))
    path.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")


def load_checkpoint(path: Path) -> RL2Checkpoint:
    """Inverse of ``save_checkpoint``; needs no network access."""
    state = flax.serialization.msgpack_restore(Path(path).read_bytes())
    config = RL2Config.from_json(json.loads(state["config"]))
    family = family_from_json(json.loads(state["family"]))
    # Shapes only: the restore needs the tree, not freshly initialised values.
    template = jax.eval_shape(lambda: init_params(config.network(family), jax.random.key(0)))
    params = flax.serialization.from_state_dict(template, state["params"])
    params = jax.tree.map(jnp.asarray, params)
    return RL2Checkpoint(config, family, params)


# --- the training entry point ---------------------------------------------------------------


def train_rl2(
    config: RL2Config,
    *,
    seed: int = 0,
    updates: int = 1000,
    max_minutes: float | None = None,
    eval_every: int = 50,
    eval_per_group: int = 32,
    eval_seed: int = 10_000,
    checkpoint: Path | None = CHECKPOINT_DIR / "rl2.msgpack",
    command: str = "",
    progress: bool = True,
) -> tuple[RL2Checkpoint, dict[str, Any]]:
    """Train for ``updates`` PPO iterations (or until ``max_minutes``), evaluating simple
    regret on held-out tasks every ``eval_every``; writes the checkpoint and model card."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    family = config.family()
    key = jax.random.key(seed)
    key, init_key = jax.random.split(key)
    train = init_train_state(config, family, init_key)
    update, evaluate = make_update(config, family), make_evaluate(config, family)
    held_out = held_out_campaigns(family, eval_seed, eval_per_group)
    steps_per_update = config.batch_size(family) * family.horizon
    history: list[dict[str, Any]] = []
    since_eval: list[UpdateMetrics] = []  # training metrics since the last evaluation
    start = time.monotonic()

    def run_eval(done: int) -> dict[str, Any]:
        regret = np.asarray(evaluate(train.params, jax.random.key(eval_seed + 1), held_out))
        entry = {
            "update": done,
            "env_steps": done * steps_per_update,
            "wall_s": round(time.monotonic() - start, 1),
        }
        if since_eval:
            means = np.mean(np.asarray(since_eval), axis=0)
            entry["train"] = dict(zip(UpdateMetrics._fields, means.round(5).tolist(), strict=True))
            since_eval.clear()
        entry.update(regret_summary(family, regret, eval_per_group))
        history.append(entry)
        return entry

    columns = (
        TextColumn("[bold]rl2"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    last_eval = run_eval(0)
    metrics, done = None, 0
    regret_key = f"simple_regret@{family.horizon}"
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("train", total=updates, info="compiling")
        for done in range(1, updates + 1):
            key, step_key = jax.random.split(key)
            train, metrics = update(train, step_key)
            since_eval.append(jax.device_get(metrics))
            elapsed = time.monotonic() - start
            out_of_time = max_minutes is not None and elapsed > 60 * max_minutes
            if done % eval_every == 0 or done == updates or out_of_time:
                last_eval = run_eval(done)
                bar.console.print(json.dumps({k: v for k, v in last_eval.items() if "/" not in k}))
            m = since_eval[-1] if since_eval else jax.device_get(metrics)
            bar.update(
                task,
                completed=done,
                info=(
                    f"{done * steps_per_update / elapsed:,.0f} env steps/s  loss {m.loss:.3f}  "
                    f"pi {m.policy_loss:.3f}  v {m.value_loss:.3f}  H {m.entropy:.2f}  "
                    f"-elbo {m.negative_elbo:.3f}  return {m.episode_return:.3f}  "
                    f"regret@T {last_eval[regret_key]:.3f}"
                ),
            )
            if out_of_time:
                break
    wall = time.monotonic() - start
    final = {k: float(v) for k, v in jax.device_get(metrics)._asdict().items()} if metrics else {}
    card = {
        "agent": "rl2",
        "command": command,
        "seed": seed,
        "prior": {
            "priors": list(config.priors),
            "dims": list(config.dims),
            "horizon": config.horizon,
            "reward_modes": list(config.reward_modes),
            "frame": family.to_json(),
        },
        "hyperparameters": config.to_json(),
        "updates": done,
        "env_steps": done * steps_per_update,
        "wall_time_s": round(wall, 1),
        "metrics": {
            "final_update": final,
            "held_out": last_eval,
            "held_out_tasks_per_group": eval_per_group,
            "held_out_seed": eval_seed,
            "regret_units": "raw simulator outcome (optimum minus best noise-free value found)",
        },
        "learning_curve": history,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()} {jax.default_backend()} x{jax.device_count()}",
    }
    result = RL2Checkpoint(config, family, train.params)
    if checkpoint is not None:
        save_checkpoint(Path(checkpoint), result, card)
    return result, card


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m agents.training.rl2 [--updates N] [--minutes M] [--seed S] ...``"""
    import argparse
    import sys

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--priors", default="fourier,gp")
    parser.add_argument("--dims", default="1,2,3,4")
    parser.add_argument("--reward-modes", default="best_found,cumulative")
    parser.add_argument("--envs-per-group", type=int, default=16)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--sequence", default="s5", choices=["s5", "lstm"])
    parser.add_argument("--learning-rate", type=float, default=RL2Config.learning_rate)
    parser.add_argument("--entropy-scale", type=float, default=PPOConfig.entropy_scale)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--minutes", type=float, default=None)
    parser.add_argument("--eval-every", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=CHECKPOINT_DIR / "rl2.msgpack")
    args = parser.parse_args(argv)
    config = RL2Config(
        priors=tuple(args.priors.split(",")),
        dims=tuple(int(d) for d in args.dims.split(",")),
        reward_modes=tuple(args.reward_modes.split(",")),
        envs_per_group=args.envs_per_group,
        epochs=args.epochs,
        sequence=args.sequence,
        learning_rate=args.learning_rate,
        ppo=PPOConfig(entropy_scale=args.entropy_scale),
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    _, card = train_rl2(
        config,
        seed=args.seed,
        updates=args.updates,
        max_minutes=args.minutes,
        eval_every=args.eval_every,
        checkpoint=args.out,
        command=" ".join(["python -m agents.training.rl2", *argv]),
    )
    summary = {"wall_time_s": card["wall_time_s"], "held_out": card["metrics"]["held_out"]}
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
