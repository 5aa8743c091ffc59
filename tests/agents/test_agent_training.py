"""VariBAsED training: tiny runs whose losses fall, fixed shapes, targets, reward modes, resume."""

import dataclasses
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import outcome_scale
from agents.networks.model import BeliefAgentNet, NetworkConfig, init_params, params_from_bytes
from agents.training import buffer as replay
from agents.training.acting import bandit_belief_gap
from agents.training.belief_model import BeliefPlanning
from agents.training.tasks import (
    Features,
    advance,
    bandit_family,
    continuous_family,
    family_from_json,
    feature_mask,
    feature_vector,
    reward_for,
    standardise,
)
from agents.training.train import (
    CHECKPOINTS,
    _learning_curve,
    frame_reference_table,
    load_state,
    save_state,
)
from agents.training.varibased import VariBAsED, VariBAsEDConfig

GAP_BOUND = 0.17  # shipped: 0.09 (k=2) to 0.15 (k=5); the collapsed belief it replaced: 0.2
TINY_NET = dict(features=8, state_size=4, num_layers=1, embed_widths=(16,), head_widths=(16,))
TINY = VariBAsEDConfig(
    envs_per_group=2,
    unroll=10,
    updates_per_iteration=4,
    batch_windows=8,
    burn_in=2,
    unroll_window=2,
    decode_window=2,
    buffer_age=3,
    particles=4,
    depth=1,
    elbo_samples=2,
)


@pytest.fixture(scope="module")
def bandit_run():
    family = bandit_family(arms=(2, 3), horizon=10)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    alg = VariBAsED(net, family, TINY)
    state = alg.init(jax.random.key(0))
    start = state
    history = []
    for _ in range(8):
        state, metrics = alg.iterate(state)
        history.append(jax.device_get(metrics))
    return alg, start, state, history


def test_tiny_run_losses_fall_and_shapes_hold(bandit_run):
    alg, start, state, history = bandit_run
    losses = np.array([m.loss for m in history])
    log_likelihood = np.array([m.log_likelihood for m in history])
    assert np.all(np.isfinite(losses))
    # the first iteration only fills the buffer past one window; compare early vs late
    assert losses[-2:].mean() < losses[1:3].mean() - 1.0
    assert log_likelihood[-2:].mean() > log_likelihood[1:3].mean()
    for a, b in zip(jax.tree.leaves(start.params), jax.tree.leaves(state.params), strict=True):
        assert a.shape == b.shape
    capacity = TINY.buffer_age * TINY.unroll
    assert int(state.buffer.filled) == capacity  # 8 segments of 10 wrapped a 30-step buffer
    assert state.buffer.data.atoms.shape == (alg.num_envs, capacity, TINY.particles, 3)
    np.testing.assert_allclose(np.asarray(state.buffer.data.probs).sum(-1), 1.0, atol=1e-5)
    windows = replay.sample_windows(state.buffer, jax.random.key(1), 3, TINY.window)
    assert windows.features.shape == (3, TINY.window, alg.family.state_dim)


def test_tasks_restart_with_a_reset_exactly_at_the_horizon(bandit_run):
    alg, _, state, _ = bandit_run
    data = jax.device_get(state.buffer.data)
    # every task is 10 steps: the step after each task end is a reset, and only those are
    ends, resets = data.task_end, data.reset
    np.testing.assert_array_equal(ends[:, :-1], resets[:, 1:])
    assert ends.mean() == pytest.approx(1 / alg.family.horizon)
    # arms beyond a task's k are never pulled
    arms = data.action.argmax(-1)
    k = np.where(data.features[..., 3 + 2] > 0, 3, 2)
    assert np.all(arms < k)


def test_exploration_replaces_actions_by_uniform_active_arms():
    family = bandit_family(arms=(2, 4), horizon=10)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    n = 4000
    chosen = jax.nn.one_hot(jnp.zeros(n, jnp.int32), family.action_dim)  # always arm 0
    mask = jnp.arange(family.action_dim) < jnp.where(jnp.arange(n) < n // 2, 2, 4)[:, None]
    mask = mask.astype(jnp.float32)
    alg = VariBAsED(net, family, TINY)
    for explore in (0.0, 0.5, 1.0):
        arms = np.asarray(alg._explore(jax.random.key(3), chosen, mask, explore).argmax(-1))
        two, four = arms[: n // 2], arms[n // 2 :]
        assert two.max() <= 1 and four.max() <= 3  # only the task's own arms
        # arm 0 is kept with probability 1 - explore and drawn with probability explore / k
        assert np.mean(two == 1) == pytest.approx(explore / 2, abs=0.03)
        assert np.mean(four == 3) == pytest.approx(explore / 4, abs=0.03)


def test_value_targets_are_td_lambda_returns_mixed_with_planner_values():
    family = bandit_family(arms=(2,), horizon=3)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    alg = VariBAsED(net, family, dataclasses.replace(TINY, td_lambda=0.5, planner_value_mix=0.25))
    rewards = jnp.array([[1.0], [0.0], [1.0], [1.0]])
    ends = jnp.array([[False], [False], [True], [False]])
    planner = jnp.array([[0.5], [0.4], [0.3], [0.2]])
    bootstrap = jnp.array([0.7])
    transitions = alg_transitions(rewards, ends, planner)
    targets = np.asarray(alg._value_targets(transitions, bootstrap))[:, 0]
    g3 = 1.0 + 0.5 * 0.7 + 0.5 * 0.7
    g2 = 1.0
    g1 = 0.0 + 0.5 * 0.3 + 0.5 * g2
    g0 = 1.0 + 0.5 * 0.4 + 0.5 * g1
    returns = np.array([g0, g1, g2, g3])
    np.testing.assert_allclose(targets, 0.25 * planner[:, 0] + 0.75 * returns, rtol=1e-6)


def alg_transitions(rewards, ends, planner):
    return types.SimpleNamespace(reward=rewards, task_end=ends, planner_value=planner)


def _fresh_features(best_found: float) -> Features:
    zero = jnp.array(0.0)
    return Features(jnp.array(0), zero, jnp.array(best_found), jnp.ones(2), zero, jnp.zeros(2))


def test_best_found_reward_telescopes_to_the_best_outcome():
    features = _fresh_features(1.0)
    total = 0.0
    for y in [-0.5, 0.3, 0.1, 1.2, 0.7]:
        total += float(reward_for(features, jnp.array(y)))
        features = advance(features, jnp.zeros(2), jnp.array(y))
    assert total == pytest.approx(1.2)
    cumulative = features._replace(best_found=jnp.array(0.0))
    assert float(reward_for(cumulative, jnp.array(-0.5))) == -0.5


@pytest.mark.parametrize("best_found", [0.0, 1.0])
def test_the_incumbent_is_the_action_of_the_highest_outcome_in_either_mode(best_found):
    features = _fresh_features(best_found)
    # all negative: the first outcome must be taken although it is below the 0 start
    for x, y in [(0.1, -0.9), (0.2, -0.4), (0.3, -0.7), (0.4, -0.4)]:
        features = advance(features, jnp.array([x, 1.0 - x]), jnp.array(y))
    assert float(features.top) == pytest.approx(-0.4)
    np.testing.assert_allclose(features.incumbent, [0.2, 0.8])  # ties keep the earlier
    family = continuous_family(priors=("fourier",), dims=(1, 2), incumbent=True)
    vector = feature_vector(features._replace(t=jnp.array(4)), family)
    assert vector.shape == (family.state_dim,)
    np.testing.assert_allclose(feature_mask(vector, family), [1.0, 1.0])
    np.testing.assert_allclose(vector[-3:], [-0.4, 0.2, 0.8], rtol=1e-6)
    without = continuous_family(priors=("fourier",), dims=(1, 2), incumbent=False)
    assert feature_vector(features, without).shape == (without.state_dim,) == (5,)


def test_training_state_round_trip_resumes_identically(bandit_run, tmp_path):
    alg, _, state, _ = bandit_run
    path = tmp_path / "state.msgpack"
    save_state(path, state)
    restored = load_state(path, alg.init(jax.random.key(5)))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored), strict=True):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(a, b)
    next_a, metrics_a = alg.iterate(state)
    next_b, metrics_b = alg.iterate(restored)
    np.testing.assert_allclose(metrics_a.loss, metrics_b.loss, rtol=1e-6)


def test_shipped_bandit_belief_tracks_the_exact_beta_posterior():
    """The shipped varibased-bandit's predictive P(y = 1 | arm, history) against the exact
    Beta(1, 1) posterior predictive (s + 1) / (n + 2), along random-pull campaigns of every
    k it serves (held-out task keys). A belief that ignores the history (the checkpoint this
    replaced predicted ~0.47 everywhere) has a gap of ~0.2."""
    weights, card = CHECKPOINTS / "varibased-bandit.msgpack", CHECKPOINTS / "varibased-bandit.json"
    if not (weights.exists() and card.exists()):
        pytest.skip("no shipped varibased-bandit checkpoint")
    config, params = params_from_bytes(weights.read_bytes())
    family = family_from_json(json.loads(card.read_text())["prior"])
    planning = BeliefPlanning(BeliefAgentNet(config), family)
    task_keys = jax.random.split(jax.random.key(2024), 32)
    gap = np.asarray(bandit_belief_gap(planning, params, task_keys, jax.random.key(7)))
    assert gap.shape == (len(family.groups), family.horizon)
    assert gap[:, 0].max() < 0.05  # before any pull every arm is a coin flip
    assert gap.mean() < GAP_BOUND


def test_learning_curve_keeps_every_held_out_record():
    """Thinning the history to ~50 points must not drop the evaluations (every 20th)."""
    history = [{"iteration": i + 1} for i in range(1000)]
    for record in history[19::20]:
        record["held_out_cumulative_regret"] = 1.0
    curve = _learning_curve(history)
    evaluated = [r for r in curve if "held_out_cumulative_regret" in r]
    assert len(evaluated) == 50
    assert len(curve) < 120
    assert [r["iteration"] for r in curve] == sorted(r["iteration"] for r in curve)


def test_train_ships_the_best_held_out_evaluation(bandit_run, tmp_path, monkeypatch):
    """The checkpoint holds the parameters of the evaluation with the lowest held-out regret,
    not the last iterate, and the model card says which iteration that was."""
    from agents.networks.model import params_from_bytes as load_params
    from agents.training import train as train_module

    alg = bandit_run[0]  # train() starts afresh from its init; its compiled step is reused
    monkeypatch.setattr(
        train_module, "preset", lambda agent, particles, depth: (alg.family, TINY, TINY_NET)
    )
    monkeypatch.setattr(train_module, "VariBAsED", lambda net, family, config, frame: alg)
    scripted = iter([3.0, 1.0, 2.0])
    seen = []

    def scripted_evaluate(alg, params, tasks, seed=0):
        seen.append(params)
        return {"bandit-2-cumulative": {"simple_regret": 0.0, "cumulative_regret": next(scripted)}}

    monkeypatch.setattr(train_module, "evaluate", scripted_evaluate)
    steps_per_iteration = alg.num_envs * TINY.unroll
    path = train_module.train(
        agent="varibased-bandit", steps=6 * steps_per_iteration, minutes=30.0, eval_every=2,
        out_dir=tmp_path / "out", work_dir=tmp_path / "work",
    )  # fmt: skip
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["selected"]["iteration"] == 4
    assert card["selected"]["held_out_cumulative_regret"] == 1.0
    _, shipped = load_params(path.read_bytes())
    for a, b in zip(jax.tree.leaves(shipped), jax.tree.leaves(seen[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    pairs = zip(jax.tree.leaves(shipped), jax.tree.leaves(seen[2]), strict=True)
    assert any(not np.array_equal(a, b) for a, b in pairs)


def test_warm_start_takes_the_checkpoint_and_adds_up_training_time(bandit_run, tmp_path):
    """``init_from``: the run starts from the checkpoint's parameters with a fresh optimiser,
    and its card's total wall time is the earlier card's plus its own."""
    from agents.networks.model import params_to_bytes
    from agents.training.train import _warm_started

    alg, _, trained, _ = bandit_run
    checkpoint = tmp_path / "varibased-bandit.msgpack"
    checkpoint.write_bytes(params_to_bytes(alg.net_config, trained.params))
    checkpoint.with_suffix(".json").write_text(json.dumps({"wall_time_s": 600.0, "call": "x"}))
    state, warm_start = _warm_started(alg, alg.init(jax.random.key(3)), checkpoint, seed=3)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(trained.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fresh = alg.optimizer.init(trained.params)
    for a, b in zip(jax.tree.leaves(state.opt_state), jax.tree.leaves(fresh), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert warm_start["total_wall_time_s"] == 600.0
    assert warm_start["earlier"]["call"] == "x"
    other = dataclasses.replace(alg.net_config, features=alg.net_config.features * 2)
    checkpoint.write_bytes(params_to_bytes(other, trained.params))
    with pytest.raises(ValueError, match="another network"):
        _warm_started(alg, state, checkpoint, seed=3)


def test_learning_rate_and_exploration_decay_to_their_final_fractions():
    from agents.training.varibased import explore_schedule, learning_rate_schedule

    steady = dataclasses.replace(TINY, explore=0.1, final_explore_fraction=0.0)
    for schedule, value in ((learning_rate_schedule, TINY.learning_rate), (explore_schedule, 0.1)):
        assert float(schedule(steady)(10**6)) == pytest.approx(value)  # constant by default
    decayed = dataclasses.replace(
        steady, decay_updates=100, final_learning_fraction=0.1, final_explore_fraction=0.0
    )
    learning_rate, explore = learning_rate_schedule(decayed), explore_schedule(decayed)
    np.testing.assert_allclose(learning_rate(0), TINY.learning_rate, rtol=1e-6)
    np.testing.assert_allclose(learning_rate(100), 0.1 * TINY.learning_rate, rtol=1e-6)
    assert learning_rate(50) < learning_rate(10)
    np.testing.assert_allclose(explore(0), 0.1, rtol=1e-6)
    assert float(explore(100)) == 0.0 and 0.0 < explore(50) < explore(10)


def test_decision_adds_up_atoms_that_repeat_an_arm():
    """Among arms the planner takes the arm with the most root mass, not the single most
    probable atom; in a box, the most probable atom."""
    arms = BeliefPlanning(None, bandit_family(arms=(2, 3), horizon=10))
    atoms, probs = jnp.array([0, 1, 1]), jnp.array([0.4, 0.3, 0.3])
    assert int(arms.decision(atoms, probs)) == 1
    box = BeliefPlanning(None, continuous_family(priors=("fourier",), dims=(4,)))
    points = jnp.array([[0.1, 0.2, 0.3, 0.4], [0.9, 0.8, 0.7, 0.6]])
    np.testing.assert_array_equal(box.decision(points, jnp.array([0.3, 0.7])), points[1])


@pytest.mark.parametrize("kind", ["box", "arms"])
def test_uniform_share_mixes_the_prior_atoms_and_their_density(kind):
    """With ``uniform_share`` the planner's prior atoms mix the policy head's draws with
    uniform ones, and ``log_prior`` is that mixture's density: the frequencies of many atoms
    match it, and a masked arm is never drawn."""
    if kind == "box":
        family = continuous_family(priors=("fourier",), dims=(1,), horizon=6)
    else:
        family = bandit_family(arms=(2, 3), horizon=10)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    params = init_params(net, jax.random.key(0))
    plain = BeliefPlanning(BeliefAgentNet(net), family)
    mixed = BeliefPlanning(BeliefAgentNet(net), family, uniform_share=0.3)
    state = plain.initial(params, family.groups[0], 0.0)  # 1 parameter, or 2 of 3 arms
    atoms = np.asarray(mixed.model.sample_actions(params, jax.random.key(1), state, 40_000))
    if kind == "box":
        frequency = np.histogram(atoms[:, 0], np.linspace(0.0, 1.0, 11))[0] / len(atoms)
        grid = (np.arange(10_000) + 0.5) / 10_000
        points = jnp.asarray(grid[:, None], jnp.float32)
    else:
        frequency = np.bincount(atoms, minlength=3) / len(atoms)
        points = jnp.arange(3)
    densities = [
        np.exp(np.asarray(jax.vmap(p.model.log_prior, (None, None, 0))(params, state, points)))
        for p in (mixed, plain)
    ]
    if kind == "box":
        # Probability per bin of width 0.1, inner bins only: the tanh-Gaussian's density
        # piles up at the edges, where a midpoint sum misses it.
        densities = [d.reshape(10, -1).mean(axis=1)[1:-1] / 10 for d in densities]
        frequency = frequency[1:-1]
        # The untrained tanh-Gaussian is far from uniform, the mixture less so.
        assert np.abs(densities[0] - densities[1]).max() > 0.005
    else:
        assert frequency[2] == 0.0 and densities[0][2] == 0.0
        np.testing.assert_allclose(densities[0].sum(), 1.0, atol=1e-5)
    np.testing.assert_allclose(frequency, densities[0], atol=0.005)
    with pytest.raises(ValueError, match="uniform_share"):
        BeliefPlanning(None, family, uniform_share=1.0)


def test_training_in_the_hosted_frame_needs_whole_tasks_and_caps_later_outcomes():
    """``frame_reference`` trains in the hosted data frame: only where every window is one
    whole task (the frame is the campaign's own), and outcomes after a near-tie of the first
    ones are capped in the loss instead of landing a thousand spreads out."""
    family = continuous_family(priors=("fourier",), dims=(1,), horizon=6)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    outcomes = np.random.default_rng(0).normal(size=(8, 6))
    cells = [("fourier", 1, mode) for mode in ("cumulative", "best_found") for _ in range(4)]
    reference = {"groups": outcome_scale.reference_table(outcomes, cells)}
    table = frame_reference_table(reference, family)
    with pytest.raises(ValueError, match="whole tasks"):
        VariBAsED(net, family, TINY, table)
    whole = dataclasses.replace(
        TINY, unroll=6, burn_in=0, unroll_window=3, decode_window=4, buffer_age=1
    )
    alg = VariBAsED(net, family, whole, table)
    state = alg.init(jax.random.key(0))
    for _ in range(3):
        state, metrics = alg.iterate(state)
        assert all(np.isfinite(np.asarray(m)) for m in metrics)
    window = jax.tree.map(lambda x: x[0, :6], state.buffer.data)
    tie = window._replace(outcome=jnp.array([0.5, 0.5 + 1e-4, 3.0, 0.0, 0.0, 0.0]))
    reframed = jax.jit(alg.reframed)  # one program for the windows below, not op by op
    seen = reframed(tie, 2)
    assert float(seen.outcome[2]) == whole.frame_target_limit
    assert float(seen.input_outcome[3]) == whole.frame_target_limit  # what a later step reads
    # the value targets: Monte-Carlo returns in the frame, in cumulative mode mixed half
    # and half (``planner_value_mix``) with the planner's value mapped into the frame
    rows = {row["mode"]: row for row in reference["groups"]}
    spread = window._replace(outcome=jnp.array([0.5, 1.5, 0.2, -0.3, 1.0, 0.0]))
    for mode in ("cumulative", "best_found"):
        features = window.features.at[:, 2].set(float(mode == "best_found"))
        mode_window = spread._replace(features=features, planner_value=jnp.full(6, 2.0))
        seen = reframed(mode_window, 2)
        if mode == "best_found":  # the improvements telescope to the best outcome
            expected = max(0.0, float(jnp.max(seen.outcome)))
        else:
            first = np.asarray(spread.outcome[:2], float)
            shift, scale = outcome_scale.campaign_frame(first, rows[mode], 0.0, 1.0)
            expected = 0.5 * (2.0 - 6 * shift) / scale + 0.5 * float(jnp.sum(seen.outcome))
        np.testing.assert_allclose(seen.value_target[0], expected, rtol=1e-4)


def test_queries_measure_uniform_designs_of_each_streams_task_and_enter_the_elbo():
    """``query_points`` uniform designs per step, inside each task's own box (padding
    dimensions zero), measured on the stream's own task (the priors are noise-free here, so
    exactly its standardised value) and decoded by the ELBO with weight ``query_coef``."""
    family = continuous_family(priors=("fourier",), dims=(1, 2), horizon=10)
    net = NetworkConfig(family.action_kind, family.action_dim, family.state_dim, **TINY_NET)
    alg = VariBAsED(net, family, dataclasses.replace(TINY, query_points=5))
    state = alg.init(jax.random.key(0))
    actions, outcomes = jax.jit(alg._queries)(jax.random.key(1), state.streams)
    assert actions.shape == (alg.num_envs, 5, 2) and outcomes.shape == (alg.num_envs, 5)
    n = TINY.envs_per_group
    for g, group in enumerate(family.groups):
        rows = slice(g * n, (g + 1) * n)
        box = np.asarray(actions[rows])
        assert np.all(box[..., group.size :] == 0) and np.all((box >= 0) & (box < 1))
        value = jax.jit(jax.vmap(jax.vmap(group.mean_outcome, (None, 0))))(
            state.streams.tasks[g], box
        )
        expected = np.asarray(standardise(group, value))
        np.testing.assert_allclose(outcomes[rows], expected, rtol=1e-5, atol=1e-5)
    for _ in range(3):
        state, metrics = alg.iterate(state)
    assert state.buffer.data.query_action.shape[-2:] == (5, 2)
    windows = replay.sample_windows(
        state.buffer, jax.random.key(2), TINY.batch_windows, TINY.window
    )
    likelihoods = []
    for coef in (0.0, 1.0):
        config = dataclasses.replace(TINY, query_points=5, query_coef=coef)
        weighted = VariBAsED(net, family, config)
        loss = jax.jit(weighted.batch_loss)  # compiled: run eagerly it took 20 s on 2 cores
        likelihoods.append(loss(state.params, jax.random.key(3), windows)[1][2])
    # the queried outcomes add their (negative) log-likelihood to the decoded one
    assert float(likelihoods[1]) < float(likelihoods[0])


def test_a_network_with_memory_trains_and_caches_each_tasks_observations():
    """With ``NetworkConfig.memory`` the cached carries remember the task so far (whole-task
    segments: the carry before step i's input holds inputs 1..i-1) and the losses fall."""
    family = continuous_family(priors=("fourier",), dims=(1, 2), horizon=10)
    net = NetworkConfig(
        family.action_kind, family.action_dim, family.state_dim, **TINY_NET, memory=10
    )
    config = dataclasses.replace(
        TINY, burn_in=0, unroll_window=7, decode_window=4, buffer_age=1, query_points=4
    )
    alg = VariBAsED(net, family, config)
    state = alg.init(jax.random.key(0))
    history = []
    for _ in range(8):
        state, metrics = alg.iterate(state)
        history.append(jax.device_get(metrics))
    log_likelihood = np.array([m.log_likelihood for m in history])
    assert np.all(np.isfinite([m.loss for m in history]))
    assert log_likelihood[-2:].mean() > log_likelihood[:2].mean()
    data = jax.device_get(state.buffer.data)
    assert np.all(data.reset[:, 0]) and not np.any(data.reset[:, 1:])
    memory = data.carry.memory
    assert np.all(memory.count[:, 1:] == np.arange(9))
    last = (memory.count[:, 2:] - 1) % 10
    written = np.take_along_axis(memory.outcomes[:, 2:], last[..., None], axis=-1)[..., 0]
    np.testing.assert_allclose(written, data.input_outcome[:, 1:-1], rtol=1e-6)
