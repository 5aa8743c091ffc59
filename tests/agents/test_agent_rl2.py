"""RL² baseline: GAE and PPO losses, a tiny recurrent-PPO run, checkpoints, the hosted agent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.base import PlanningBudget, configure_belief, dumps_belief, loads_belief
from agents.belief import laplace
from agents.space import DesignSpace
from agents.trained.rl2 import RL2Agent, calibrate
from agents.training import rl2
from agents.training.ppo import PPOConfig, generalized_advantages, ppo_losses
from agents.training.tasks import feature_vector
from tests.agents.ood_checks import assert_ring_score_matches_trace
from tests.agents.scale_checks import assert_units_do_not_matter

TINY = rl2.RL2Config(
    priors=("fourier",),
    dims=(1, 2),
    horizon=6,
    envs_per_group=8,
    epochs=2,
    features=16,
    num_layers=1,
    latent_dim=8,
    widths=(16,),
    learning_rate=1e-3,
)
UPDATES, EVAL_EVERY = 16, 4


def test_gae_matches_the_backward_recursion():
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(2, 7)).astype(np.float32)
    terminal = np.array([0, 0, 1, 0, 0, 0, 0], bool)
    bootstrap, gamma, lam = 0.5, 0.9, 0.8
    expected, running = np.zeros(7), 0.0
    for t in reversed(range(7)):
        next_value = bootstrap if t == 6 else values[t + 1]
        keep = 0.0 if terminal[t] else 1.0
        delta = rewards[t] + gamma * keep * next_value - values[t]
        running = delta + gamma * lam * keep * running
        expected[t] = running
    got = generalized_advantages(
        jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(terminal), jnp.float32(bootstrap),
        gamma, lam,
    )  # fmt: skip
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_ppo_losses_improve_a_gaussian_policy_on_a_quadratic_reward():
    """One-step episodes, reward -(a - 2)^2: the clipped surrogate moves the mean to 2."""
    config = PPOConfig(entropy_scale=0.0)
    params = {"mean": jnp.float32(0.0), "log_std": jnp.float32(0.0)}

    def log_prob(p, a):
        return -0.5 * ((a - p["mean"]) / jnp.exp(p["log_std"])) ** 2 - p["log_std"]

    def loss(p, a, behaviour, advantages):
        entropy = jnp.full(a.shape, p["log_std"])
        zeros = jnp.zeros_like(a)
        return ppo_losses(
            log_prob(p, a), behaviour, advantages, zeros, zeros, entropy, config
        ).total

    @jax.jit
    def iteration(p, key):
        a = p["mean"] + jnp.exp(p["log_std"]) * jax.random.normal(key, (256,))
        rewards = -((a - 2.0) ** 2)
        advantages = rewards - rewards.mean()  # a constant baseline
        behaviour = log_prob(p, a)
        for _ in range(4):
            grads = jax.grad(loss)(p, a, behaviour, advantages)
            p = jax.tree.map(lambda x, g: x - 0.05 * g, p, grads)
        return p, rewards.mean()

    returns = []
    for key in jax.random.split(jax.random.key(0), 40):
        params, mean_return = iteration(params, key)
        returns.append(float(mean_return))
    assert abs(float(params["mean"]) - 2.0) < 0.3
    assert np.mean(returns[-5:]) > np.mean(returns[:5]) + 2.0


def test_clipped_surrogate_stops_the_gradient_outside_the_trust_region():
    advantages = jnp.ones(4)
    behaviour = jnp.zeros(4)
    zeros = jnp.zeros(4)

    def policy_loss(log_prob):
        return ppo_losses(log_prob, behaviour, advantages, zeros, zeros, zeros, PPOConfig()).policy

    inside = jax.grad(policy_loss)(jnp.full(4, 0.1))
    outside = jax.grad(policy_loss)(jnp.full(4, 0.5))  # ratio e^0.5 > 1.3
    assert np.all(np.asarray(inside) < 0) and np.allclose(outside, 0.0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    path = tmp_path_factory.mktemp("rl2") / "rl2.msgpack"
    checkpoint, card = rl2.train_rl2(
        TINY,
        seed=1,
        updates=UPDATES,
        eval_every=EVAL_EVERY,
        eval_per_group=4,
        checkpoint=path,
        progress=False,
    )
    calibrate(path, per_group=4, data_scaled=True)
    return path, checkpoint, card


def test_tiny_run_shapes_and_falling_losses(trained):
    _, checkpoint, card = trained
    family = checkpoint.family
    campaigns = rl2.sample_campaigns(family, jax.random.key(5), 3)
    traj = rl2.rollout(TINY, family, checkpoint.params, jax.random.key(6), campaigns)
    b, t, a = 6, TINY.horizon, family.action_dim
    assert traj.action.shape == (b, t, a) and traj.state.shape == (b, t, family.state_dim)
    assert traj.reward.shape == traj.log_prob.shape == traj.value.shape == (b, t)
    assert np.all((traj.action >= 0) & (traj.action <= 1))
    assert np.all(np.asarray(traj.action)[:3, :, 1] == 0)  # D = 1 tasks: the padded dim
    assert np.all(np.isfinite(np.asarray(traj.log_prob)))
    curve = card["learning_curve"]
    assert [c["update"] for c in curve] == list(range(0, UPDATES + 1, EVAL_EVERY))
    assert card["updates"] == UPDATES and card["wall_time_s"] > 0
    assert set(card) >= {"command", "seed", "prior", "hyperparameters", "metrics", "date"}


def test_tiny_run_belief_loss_falls_and_ppo_metrics_stay_sane(trained):
    """Training metrics of the card's learning curve, averaged between evaluations. (Returns
    of meta-RL do not rise reliably in 16 updates; the PPO machinery is checked on its own
    above, and here the outcome model, which learns fast, must improve.)"""
    curve = [entry["train"] for entry in trained[2]["learning_curve"][1:]]
    assert curve[-1]["negative_elbo"] < curve[0]["negative_elbo"] - 0.1
    for entry in curve:
        assert all(np.isfinite(v) for v in entry.values())
        assert 0.0 <= entry["clip_fraction"] <= 1.0 and entry["approx_kl"] >= 0.0


def test_checkpoint_round_trip(trained):
    path, checkpoint, _ = trained
    loaded = rl2.load_checkpoint(path)
    assert loaded.config == TINY
    assert loaded.family.to_json() == checkpoint.family.to_json()
    for a, b in zip(
        jax.tree.leaves(loaded.params), jax.tree.leaves(checkpoint.params), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def _space(d):
    return DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(d)]
    )


def test_hosted_agent_update_summarize_propose(trained):
    path, _, _ = trained
    agent = RL2Agent(path)
    space = _space(2)
    belief = agent.init_belief(space, seed=0)
    summary = agent.summarize(space, belief, np.zeros((3, 2)))
    assert summary.step == 0 and summary.consecutive_kl == 0.0 and summary.ood_score == 0.0
    rng = np.random.default_rng(0)
    entropies = []
    for _ in range(4):
        belief = agent.update(space, belief, rng.uniform(size=2), float(rng.normal()))
        belief = loads_belief(dumps_belief(belief))  # what the service stores
        summary = agent.summarize(space, belief, rng.uniform(size=(5, 2)))
        entropies.append(summary.entropy)
        assert summary.consecutive_kl >= -1e-4 and np.isfinite(summary.ood_score)
        assert summary.mean.shape == summary.std.shape == (5,) and np.all(summary.std > 0)
    assert summary.step == 4
    assert all(b < a for a, b in zip(entropies[:-1], entropies[1:], strict=True))  # Markov
    assert np.linalg.eigvalsh(belief["precision"]).min() > 0

    pending = rng.uniform(size=(2, 2))
    proposal = agent.propose(space, belief, pending, 3, PlanningBudget(), jax.random.key(0))
    assert proposal.points.shape == (3, 2) and proposal.candidate_index is None
    assert np.all((proposal.points >= 0) & (proposal.points <= 1))
    again = agent.propose(space, belief, pending, 3, PlanningBudget(), jax.random.key(0))
    np.testing.assert_array_equal(proposal.points, again.points)


def test_hosted_agent_replay_rebuilds_the_identical_belief(trained):
    """The service replays the observation log to rebuild a belief, and continues from
    snapshots (npz round trips): every path must give the same arrays, bit for bit."""
    agent = RL2Agent(trained[0])
    space = _space(2)
    rng = np.random.default_rng(3)
    log = [(rng.uniform(size=2), float(rng.normal())) for _ in range(agent.ood_window + 2)]

    def replay(through_snapshots: bool):
        belief = agent.init_belief(space, seed=0)
        for x, y in log:
            belief = agent.update(space, belief, x, y)
            if through_snapshots:
                belief = loads_belief(dumps_belief(belief))
        return belief

    first, again, restored = replay(False), replay(False), replay(True)
    assert set(first) == set(restored)
    for name in first:
        np.testing.assert_array_equal(first[name], again[name], err_msg=name)
        np.testing.assert_array_equal(first[name], restored[name], err_msg=name)
        assert first[name].dtype == restored[name].dtype


def test_hosted_agent_ood_score_is_the_calibrated_surprise_of_its_recent_observations(trained):
    agent = RL2Agent(trained[0])
    assert agent.ood["score"] == "gp-evidence" and agent.ood["campaigns"] == 4 * 2
    assert_ring_score_matches_trace(agent, _space(1), raw_ring=True)


def test_hosted_agent_takes_outcomes_in_any_units(trained):
    assert_units_do_not_matter(RL2Agent(trained[0]), PlanningBudget())


def test_hosted_agent_pool_proposals_are_distinct_and_unused(trained):
    path, _, _ = trained
    agent = RL2Agent(path)
    candidates = [
        {"x0": float(a), "x1": float(b)} for a, b in np.random.default_rng(1).uniform(size=(12, 2))
    ]
    space = DesignSpace.build(_space(2).parameters, candidates)
    belief = agent.init_belief(space, seed=0)
    excluded = np.zeros(12, bool)
    excluded[[0, 3, 5]] = True
    proposal = agent.propose(
        space, belief, np.zeros((0, 2)), 5, PlanningBudget(), jax.random.key(2), excluded
    )
    index = proposal.candidate_index
    assert len(set(index.tolist())) == 5 and not excluded[index].any()
    np.testing.assert_array_equal(proposal.points, space.pool[index])
    with pytest.raises(ValueError):
        agent.propose(
            space, belief, np.zeros((0, 2)), 10, PlanningBudget(), jax.random.key(2), excluded
        )


def test_hosted_agent_refuses_what_it_was_not_trained_for(trained):
    agent = RL2Agent(trained[0])
    assert agent.unsupported_reason(_space(2)) is None
    assert "up to 2" in agent.unsupported_reason(_space(3))
    categorical = DesignSpace.build([{"name": "c", "type": "categorical", "choices": ["a", "b"]}])
    assert agent.unsupported_reason(categorical) is not None


def test_agent_precision_increment_matches_finite_differences(trained):
    """The Markov update adds J J^T, J = d z / d phi of the real network at phi_t."""
    agent = RL2Agent(trained[0])
    space = _space(1)
    first, (x, y) = (np.array([0.3]), 0.2), (np.array([0.8]), -0.4)
    after = agent.update(space, agent.update(space, agent.init_belief(space, 0), *first), x, y)
    # The second outcome re-standardises the first: the belief before it, in that frame.
    shift, scale = agent.outcome_frame(space, after)
    start = agent._arrays(space, agent.init_belief(space, 0))
    z_first = np.float32((first[1] - shift) / scale)
    before = jax.device_get(agent._update(start, agent.action_vector(space, first[0]), z_first))
    hyper = agent.hyper_state(space, after)
    phi = np.asarray(agent._codec.to_phi(hyper.carry), np.float64)
    u = np.concatenate([
        agent.action_vector(space, x), [(y - shift) / scale],
        np.asarray(feature_vector(hyper.features, agent.family)),
    ])  # fmt: skip
    readout = jax.jit(agent._readout(agent.params))
    eps, columns = 1e-2, []
    for j in range(phi.size):
        step = np.zeros_like(phi)
        step[j] = eps
        plus = readout(jnp.asarray(phi + step, jnp.float32), jnp.asarray(u, jnp.float32))
        minus = readout(jnp.asarray(phi - step, jnp.float32), jnp.asarray(u, jnp.float32))
        columns.append((np.asarray(plus) - np.asarray(minus)) / (2 * eps))
    jac = np.stack(columns, axis=-1)
    increment = after["precision"] - before["precision"]
    np.testing.assert_allclose(
        increment, jac @ jac.T, rtol=0.05, atol=0.05 * np.abs(increment).max()
    )
    assert laplace.entropy(
        laplace.GaussianBelief(after["mean"], after["precision"])
    ) < laplace.entropy(laplace.GaussianBelief(before["mean"], before["precision"]))


@pytest.mark.parametrize("mode", ["cumulative", "best_found"])
def test_hosted_agent_takes_the_campaign_reward_mode(trained, mode):
    """A ``reward`` key set after ``init_belief`` (as the service and the harness do) picks
    the mode the first update runs in, and the mode then stays fixed."""
    agent = RL2Agent(trained[0])
    space = _space(1)
    other = "best_found" if mode == "cumulative" else "cumulative"
    belief, takes = configure_belief(agent.init_belief(space, 0, reward=other), 20, mode)
    assert takes
    belief = agent.update(space, belief, np.array([0.4]), 0.3)
    assert str(belief["reward"]) == mode
    assert float(belief["best_found"]) == float(mode == "best_found")
    later, _ = configure_belief(belief, 20, other)
    assert float(agent.update(space, later, np.array([0.6]), 0.1)["best_found"]) == float(
        mode == "best_found"
    )
