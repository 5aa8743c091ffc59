"""The shipped VariBAsED agents end to end through the Agent interface (skipped without
their checkpoints in agents/checkpoints/)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import outcome_scale
from agents.base import PlanningBudget, configure_belief, dumps_belief, loads_belief
from agents.space import DesignSpace
from agents.trained.varibased import (
    VariBAsEDAgent,
    VariBAsEDBanditAgent,
    available,
    opening_pair,
)
from agents.training.acting import hosted_hyper
from agents.training.train import frame_reference_table, preset
from agents.training.varibased import Transition, VariBAsED
from simulators import fourier
from tests.agents.ood_checks import assert_ring_score_matches_trace
from tests.agents.scale_checks import assert_units_do_not_matter

SMALL = PlanningBudget(particles=8, depth=2)


def _require(name):
    if not available(name):
        pytest.skip(f"no shipped checkpoint agents/checkpoints/{name}.msgpack (train it first)")


@pytest.fixture(scope="module")
def continuous_agent():
    _require("varibased")
    return VariBAsEDAgent(prior="fourier")


@pytest.fixture(scope="module")
def searching_agent():
    """The shipped agent without the ascent after its search: it proposes the search's pick."""
    _require("varibased")
    return type("SearchOnly", (VariBAsEDAgent,), {"reward_ascent_steps": 0})(prior="fourier")


@pytest.fixture(scope="module")
def bandit_agent():
    _require("varibased-bandit")
    return VariBAsEDBanditAgent()


def test_a_summary_before_any_data_is_in_the_campaigns_reward_mode(continuous_agent):
    """The service and the harness set the reward mode after ``init_belief``; a summary
    (the dashboard's first view) must read the belief of that mode, as propose does."""
    agent = continuous_agent
    space = DesignSpace.build([{"name": "x", "type": "continuous", "low": 0.0, "high": 1.0}])
    query = np.linspace(0, 1, 5)[:, None]
    configured, _ = configure_belief(agent.init_belief(space, 0), 20, "cumulative")
    direct = agent.init_belief(space, 0, "cumulative")
    np.testing.assert_allclose(
        agent.summarize(space, configured, query).mean, agent.summarize(space, direct, query).mean
    )


def test_fourier_campaign_of_five_steps(continuous_agent):
    agent = continuous_agent
    space = DesignSpace.build([{"name": "x", "type": "continuous", "low": 0.0, "high": 1.0}])
    task = fourier.Fourier(dims=1).sample_task(jax.random.key(3))
    belief = agent.init_belief(space, seed=0)
    query = np.linspace(0, 1, 7)[:, None]
    entropies = []
    for step in range(5):
        proposal = agent.propose(space, belief, np.zeros((0, 1)), 1, SMALL, jax.random.key(step))
        assert proposal.points.shape == (1, 1)
        assert 0.0 <= proposal.points[0, 0] <= 1.0
        y = float(fourier.value(task, proposal.points[0]))
        belief = loads_belief(dumps_belief(agent.update(space, belief, proposal.points[0], y)))
        summary = agent.summarize(space, belief, query)
        assert summary.step == step + 1
        assert summary.mean.shape == summary.std.shape == (7,)
        assert np.all(np.isfinite(summary.mean)) and np.all(summary.std > 0)
        assert summary.consecutive_kl >= 0.0 and np.isfinite(summary.ood_score)
        entropies.append(summary.entropy)
    assert np.all(np.isfinite(entropies))
    # the update is a pure function of (belief, x, y)
    again = agent.update(space, belief, np.array([0.5]), 1.0)
    twice = agent.update(space, belief, np.array([0.5]), 1.0)
    for k in again:
        np.testing.assert_array_equal(again[k], twice[k])


def test_continuous_ood_score_is_the_calibrated_surprise_of_its_recent_observations(
    continuous_agent,
):
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(3)]
    )
    assert continuous_agent.ood["score"] == "gp-evidence"
    assert_ring_score_matches_trace(continuous_agent, space, raw_ring=True)


def test_a_request_without_a_budget_plans_with_the_model_cards(searching_agent):
    # Without the ascent: its uniform starts can reach the same peak whatever the search
    # picked.
    agent = searching_agent
    card = PlanningBudget(**agent.card["planner_default"])
    other = PlanningBudget(particles=2 * card.particles, depth=card.depth + 1)
    space = DesignSpace.build([{"name": "x", "type": "continuous", "low": 0.0, "high": 1.0}])
    belief = agent.init_belief(space, seed=0, reward="cumulative")

    def points(budget):
        return agent.propose(space, belief, np.zeros((0, 1)), 3, budget, jax.random.key(5)).points

    np.testing.assert_array_equal(points(PlanningBudget()), points(card))
    assert not np.array_equal(points(PlanningBudget()), points(other))


def test_a_box_campaign_opens_with_a_point_and_its_antipode(continuous_agent):
    """A fresh box campaign's first two experiments are a uniform point and the point half
    the cube away in every coordinate: asked for one at a time, as one batch, or with the
    first pending. Once two are run or pending the planner proposes."""
    agent = continuous_agent
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": -1.0, "high": 2.0} for i in range(2)]
    )
    nothing = np.zeros((0, 2))
    for mode in ("cumulative", "best_found"):
        belief = agent.init_belief(space, 0, mode)
        firsts = []
        for seed in range(3):
            pair = agent.propose(space, belief, nothing, 2, SMALL, jax.random.key(seed)).points
            np.testing.assert_allclose(pair[1], (pair[0] + 0.5) % 1.0, atol=1e-6)
            first = agent.propose(space, belief, nothing, 1, SMALL, jax.random.key(seed)).points
            beside = agent.propose(space, belief, first, 1, SMALL, jax.random.key(seed)).points
            np.testing.assert_allclose(beside[0], (first[0] + 0.5) % 1.0, atol=1e-6)
            ran = agent.update(space, belief, first[0], 0.3)
            second = agent.propose(space, ran, nothing, 1, SMALL, jax.random.key(seed)).points
            np.testing.assert_array_equal(second, beside)
            firsts.append(first[0])
        assert len({tuple(f) for f in firsts}) == 3  # a uniform draw per key
    done = np.stack([first[0], second[0]])
    assert opening_pair(space, done, 2, jax.random.key(0)).shape == (0, 2)


def test_batches_with_pending_experiments_and_pools(continuous_agent):
    agent = continuous_agent
    box = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": -1.0, "high": 2.0} for i in range(2)]
    )
    belief = agent.init_belief(box, seed=0)
    pending = np.array([[0.2, 0.3], [0.7, 0.1]])
    proposal = agent.propose(box, belief, pending, 3, SMALL, jax.random.key(0))
    assert proposal.points.shape == (3, 2)
    assert len({tuple(p) for p in proposal.points}) == 3

    rng = np.random.default_rng(0)
    candidates = [{"x0": float(a), "x1": float(b)} for a, b in rng.uniform(-1, 2, (12, 2))]
    pool = DesignSpace.build(box.parameters, candidates)
    excluded = np.zeros(12, bool)
    excluded[[1, 4]] = True
    proposal = agent.propose(pool, belief, np.zeros((0, 2)), 4, SMALL, jax.random.key(1), excluded)
    index = proposal.candidate_index
    assert len(set(index.tolist())) == 4 and not excluded[index].any()
    np.testing.assert_allclose(proposal.points, pool.pool[index])
    with pytest.raises(ValueError, match="only 10 unused candidates left, 11 requested"):
        agent.propose(pool, belief, np.zeros((0, 2)), 11, SMALL, jax.random.key(1), excluded)


def test_the_conditioned_predictive_interpolates_the_remembered_observations(continuous_agent):
    """Both residual fits of ``corrected_outcome`` (over the decoder reading its memory, and
    from the latent alone) interpolate what was measured, so their mixture does; away from
    the data it is unsure."""
    agent = continuous_agent
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)]
    )
    belief = agent.init_belief(space, 0, "cumulative")
    for x in np.random.default_rng(5).uniform(size=(5, 2)):
        belief = agent.update(space, belief, x, float(np.sin(6 * x).sum()))
    hyper = agent._hyper(belief)
    memory = hyper.carry.memory
    measured = int(memory.count)
    predictive = _predictive_fn(agent)
    at_data = predictive(agent.params, hyper, memory.actions[:measured])
    np.testing.assert_allclose(at_data.mean, memory.outcomes[:measured], atol=0.05)
    far = predictive(
        agent.params, hyper, agent.action_vector(space, np.array([[0.0, 1.0], [1.0, 0.0]]))
    )
    assert float(jnp.exp(at_data.log_std).max()) < 0.5 * float(jnp.exp(far.log_std).min())


# The planning model's functions compiled whole for the checks below: dispatched op by op,
# the residual GP's solves took some 20 s per test on two cores.
@functools.cache
def _predictive_fn(agent):
    """The predictive conditioned on the remembered observations at frame actions [N, A]."""
    return jax.jit(
        lambda params, hyper, actions: jax.vmap(agent.planning.corrected_outcome(params, hyper))(
            actions
        )
    )


@functools.cache
def _acquisition_fn(agent):
    def acquisition(params, hyper, action, bonus):
        dist = agent.planning.corrected_outcome(params, hyper)(action)
        reward = agent.planning.expected_reward(dist, hyper.features)
        return reward + bonus * jnp.exp(dist.log_std)

    return jax.jit(acquisition)


@functools.cache
def _ascent_fn(agent):
    return jax.jit(agent.planning.ascend_reward, static_argnums=(4, 5, 6))


def _acquisition(agent, space, hyper, point, bonus=0.0) -> float:
    """The reward mode's immediate expected reward plus ``bonus`` stds at a frame point, on
    the predictive conditioned on the remembered observations."""
    action = agent.action_vector(space, np.asarray(point)[: space.frame_dim])
    return float(_acquisition_fn(agent)(agent.params, hyper, action, bonus))


def test_a_pick_climbs_the_acquisition_of_its_reward_mode(continuous_agent, searching_agent):
    """After a box search the pick ascends the expected improvement in best_found mode and
    the mean plus ``_exploration(t)`` stds in cumulative mode, of the predictive conditioned
    on the remembered observations: never lower than the search's own pick, inside the cube,
    padded coordinates zero."""
    agent = continuous_agent
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)]
    )
    rng = np.random.default_rng(3)
    for mode in ("cumulative", "best_found"):
        belief = agent.init_belief(space, 0, mode)
        for x in rng.uniform(size=(4, 2)):
            belief = agent.update(space, belief, x, float(np.sin(6 * x).sum()))
        hyper = agent._hyper(belief)
        bonus = float(agent._exploration(hyper.features.t)) if mode == "cumulative" else 0.0
        climbed = 0
        for seed in range(3):
            key = jax.random.key(seed)
            point = agent.propose(space, belief, np.zeros((0, 2)), 1, SMALL, key).points[0]
            picked = searching_agent.propose(space, belief, np.zeros((0, 2)), 1, SMALL, key)
            picked = picked.points[0]
            assert np.all((point >= 0) & (point <= 1))
            assert _acquisition(agent, space, hyper, point, bonus) >= _acquisition(
                agent, space, hyper, picked, bonus
            )
            climbed += not np.array_equal(point, picked)
        assert climbed > 0, mode

    start = jnp.array([0.3, 0.6, 0.0, 0.0])
    ascend = _ascent_fn(agent)
    end = ascend(agent.params, None, hyper, start, 30, 0.01)
    np.testing.assert_array_equal(end[2:], 0.0)
    assert not np.array_equal(end, start)

    # Uniform starts join the pick's: the best end is never worse than the pick's own, and
    # for some draws of them it is better.
    improved = 0
    for seed in range(4):
        wider = ascend(agent.params, jax.random.key(seed), hyper, start, 30, 0.01, 4)
        np.testing.assert_array_equal(wider[2:], 0.0)
        gain = _acquisition(agent, space, hyper, wider) - _acquisition(agent, space, hyper, end)
        assert gain >= -1e-6
        improved += gain > 1e-6
    assert improved > 0


def test_the_cumulative_bonus_falls_to_zero_at_the_last_experiment(continuous_agent):
    agent = continuous_agent
    horizon = agent.family.horizon
    bonus = [float(agent._exploration(jnp.asarray(t))) for t in range(horizon + 1)]
    assert bonus[0] == pytest.approx(agent.exploration_bonus)
    assert all(a > b for a, b in zip(bonus[: horizon - 1], bonus[1:horizon], strict=True))
    assert bonus[horizon - 1] == bonus[horizon] == 0.0


def test_pool_atoms_mix_the_policy_density_with_a_uniform_draw(continuous_agent):
    """Over a pool the planner's prior is the policy density over the unused candidates mixed
    with a uniform draw over them (``uniform_share``): a used candidate has no mass, every
    unused one at least its uniform share."""
    agent = continuous_agent
    rng = np.random.default_rng(3)
    candidates = [{"x0": float(a), "x1": float(b)} for a, b in rng.uniform(0, 1, (12, 2))]
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)],
        candidates,
    )
    hyper = agent._hyper(agent.init_belief(space, seed=0))
    free = np.ones(12, bool)
    free[[1, 4]] = False
    params = (agent.params, agent.action_vector(space, space.pool), free)
    log_prior = jax.jit(jax.vmap(agent.pool_model.log_prior, (None, None, 0)))
    probs = np.exp(np.asarray(log_prior(params, hyper, jnp.arange(12))))
    assert agent.uniform_share > 0
    assert probs[~free].sum() == 0.0
    np.testing.assert_allclose(probs.sum(), 1.0, atol=1e-5)
    assert probs[free].min() >= agent.uniform_share / free.sum() - 1e-6


def test_three_arm_bandit_campaign(bandit_agent):
    agent = bandit_agent
    space = DesignSpace.build([{"name": "arm", "type": "categorical", "choices": ["a", "b", "c"]}])
    assert agent.unsupported_reason(space) is None
    belief = agent.init_belief(space, seed=0)
    for step in range(6):
        proposal = agent.propose(space, belief, np.zeros((0, 3)), 1, SMALL, jax.random.key(step))
        x = proposal.points[0]
        assert x.sum() == 1.0 and set(np.unique(x)) <= {0.0, 1.0}
        belief = agent.update(space, belief, x, float(np.argmax(x) == 0))
    with pytest.raises(ValueError, match="binary"):
        agent.update(space, belief, np.eye(3)[0], 0.5)
    summary = agent.summarize(space, belief, np.eye(3))
    assert summary.step == 6
    assert np.all((summary.mean >= 0) & (summary.mean <= 1))
    batch = agent.propose(space, belief, np.eye(3)[:1], 2, SMALL, jax.random.key(9))
    assert batch.points.shape == (2, 3)


def test_bandit_belief_tracks_successes(bandit_agent):
    """After many successes on arm a and failures on arm b, the predictive ranks them."""
    agent = bandit_agent
    space = DesignSpace.build([{"name": "arm", "type": "categorical", "choices": ["a", "b"]}])
    belief = agent.init_belief(space, seed=0)
    for _ in range(6):
        belief = agent.update(space, belief, np.eye(2)[0], 1.0)
        belief = agent.update(space, belief, np.eye(2)[1], 0.0)
    mean = agent.summarize(space, belief, np.eye(2)).mean
    assert mean[0] > mean[1] + 0.3


@pytest.mark.parametrize("ascent", ["none", "best_found", "cumulative"])
def test_merged_proposals_equal_lone_ones(continuous_agent, searching_agent, ascent):
    """``propose_many`` (one vmapped search for every campaign's first item) returns what
    each campaign's own ``propose`` returns, batches and pending experiments included, with
    or without the ascent of either reward mode, for campaigns of different dimensions (whose
    ascents score different numbers of uniform points)."""
    from agents.base import ProposalRequest
    from agents.trained.varibased import REWARD_ASCENT_LEARNING_RATE

    agent = searching_agent if ascent == "none" else continuous_agent
    reward = "cumulative" if ascent == "cumulative" else "best_found"
    rng = np.random.default_rng(0)
    requests = []
    for c, dims in enumerate((2, 4, 2)):
        space = DesignSpace.build(
            [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(dims)]
        )
        belief = agent.init_belief(space, seed=c, reward=reward)
        for _ in range(c + 2):  # past the opening pair: every campaign searches
            belief = agent.update(space, belief, rng.uniform(size=dims), float(rng.normal()))
        pending = rng.uniform(size=(1, dims)) if c == 1 else np.zeros((0, dims))
        count = 2 if c == 2 else 1
        requests.append(
            ProposalRequest(space, belief, pending, count, SMALL, jax.random.key(10 + c))
        )
    merged = agent.propose_many(requests)
    # Merged, the GP solves of the ascent run batched, alone on LAPACK
    # (agents/cpu_linalg.py). Near the peak Adam's normalised steps turn their float32
    # rounding into moves of a step or so, and a batch's second point searches after a
    # fantasy at the first.
    tolerance = 1e-4 if ascent == "none" else 2 * REWARD_ASCENT_LEARNING_RATE
    for request, proposal in zip(requests, merged, strict=True):
        alone = agent.propose(*request)
        assert proposal.points.shape == (request.count, request.space.frame_dim)
        np.testing.assert_allclose(proposal.points, alone.points, atol=tolerance)


def test_pending_experiments_are_fantasised_in_one_scan_as_one_by_one(continuous_agent):
    """The planning state after the pending experiments (one compiled scan over them,
    padded to a power of two) is the state of fantasising them one at a time."""
    agent = continuous_agent
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)]
    )
    belief = agent.update(space, agent.init_belief(space, seed=0), np.array([0.4, 0.6]), 0.3)
    pending = np.random.default_rng(1).uniform(size=(3, 2))
    key = jax.random.key(5)
    request = (space, belief, pending, 1, SMALL, key)
    from agents.base import ProposalRequest
    from agents.trained.varibased import _request_keys

    planned = agent._plan(ProposalRequest(*request)).hyper
    fantasy_key = _request_keys(key, 1)[0]
    expected = agent._hyper(belief)
    for i, x in enumerate(pending):
        expected = agent._fantasise(
            expected,
            agent.action_vector(space, x),
            jax.random.fold_in(fantasy_key, i),
        )
    for got, want in zip(jax.tree.leaves(planned), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_a_campaign_in_other_units_gets_the_same_proposals_and_its_own_units_back(
    continuous_agent,
):
    assert_units_do_not_matter(continuous_agent, SMALL)


@pytest.mark.parametrize("count", [1, 5, 8, 11])
def test_the_parallel_history_replay_is_the_step_by_step_one(continuous_agent, count):
    """``absorb_history`` (one ``encode`` call over the left-padded history) gives the
    belief that ``count`` ``absorb`` steps give (the memory's too, past its padding)."""
    agent = continuous_agent
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(3)]
    )
    rng = np.random.default_rng(count)
    history = outcome_scale.empty_history(agent.family.action_dim)
    for _ in range(count):
        x = agent.action_vector(space, rng.uniform(size=3))
        history = outcome_scale.with_observation(history, x, rng.normal())
    arrays = outcome_scale.padded_history(*history.values())
    start = agent._state(agent.init_belief(space, 0, "best_found"))
    parallel = jax.jit(functools.partial(agent._replay_fn, agent.params))(start, *arrays)
    steps = outcome_scale.stepwise(functools.partial(agent._update_fn, agent.params))
    one_by_one = jax.jit(steps)(start, *arrays)
    assert int(parallel["t"]) == count
    for name in one_by_one:
        np.testing.assert_allclose(parallel[name], one_by_one[name], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("mode", ["cumulative", "best_found"])
def test_training_in_the_hosted_frame_sees_what_the_hosted_agent_sees(continuous_agent, mode):
    """``acting.hosted_hyper`` (held-out regret in the data frame) and
    ``VariBAsED.reframed`` (the loss in it) give the belief the hosted agent holds after the
    same campaign in the prior's raw units, at every step."""
    agent, dims, steps = continuous_agent, 2, 7
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0, "high": 1} for i in range(dims)]
    )
    group, horizon = agent.group(space), agent.family.horizon
    table = frame_reference_table(agent.card["outcome_reference"], agent.family)
    rng = np.random.default_rng(5)
    actions = np.zeros((horizon, agent.family.action_dim), np.float32)
    actions[:, :dims] = rng.uniform(size=(horizon, dims))
    standardised = rng.normal(size=horizon).astype(np.float32)
    start = agent.planning.initial(agent.params, group, float(mode == "best_found"))
    window = Transition(*[None] * len(Transition._fields))._replace(
        reset=jnp.arange(horizon) == 0,
        input_action=np.concatenate([np.zeros_like(actions[:1]), actions[:-1]]),
        features=np.repeat(np.asarray(agent.planning.features(start))[None], horizon, 0),
        carry=jax.tree.map(lambda c: c[None], start.carry),
        action=actions,
        outcome=standardised,
        planner_value=np.zeros(horizon, np.float32),
        query_outcome=np.zeros((horizon, 0), np.float32),
    )
    alg = VariBAsED(agent.net.config, agent.family, preset("varibased", 8, 2)[1], table)

    @jax.jit  # one program for every step: op by op it took tens of seconds
    def training_beliefs(n, padded_actions, padded_outcomes):
        history = (padded_actions, padded_outcomes, n)
        hosted = hosted_hyper(agent.planning, agent.params, table, start, history)
        seen = alg.reframed(window, n)
        _, beliefs = agent.net.apply(
            agent.params, start.carry, seen.input_action, seen.input_outcome, seen.features,
            seen.reset, method="encode",
        )  # fmt: skip
        return hosted.belief.mean, beliefs.mean[n], hosted.features.best

    belief = agent.init_belief(space, 0, mode)
    for n in range(1, steps):
        x = actions[n - 1, :dims]
        y = group.outcome_mean + group.outcome_std * float(standardised[n - 1])
        belief = agent.update(space, belief, x, y)
        padded = np.zeros_like(actions), np.zeros(horizon, np.float32)
        padded[0][horizon - n :], padded[1][horizon - n :] = actions[:n], standardised[:n]
        hosted_mean, trained_mean, hosted_best = training_beliefs(n, *padded)
        for mean in (hosted_mean, trained_mean):
            np.testing.assert_allclose(mean, belief["mean"], rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(hosted_best, belief["best"], rtol=1e-4, atol=1e-5)
