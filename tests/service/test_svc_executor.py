"""The planner executor: one thread for all agent calls, merging of concurrent proposal
requests with a bounded wait, the persistent compilation cache."""

from __future__ import annotations

import gc
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.base import PlanningBudget, Proposal, ProposalRequest
from agents.baselines.gp_agents import GPExpectedImprovement, GPThompson
from agents.baselines.random import RandomAgent
from agents.space import DesignSpace
from service import executor, metrics


@pytest.fixture(autouse=True)
def _unfrozen():
    """A warm-up freezes the objects alive at its end; the rest of the suite collects them
    as usual."""
    yield
    gc.unfreeze()


BOX = DesignSpace.build(
    [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)]
)
POOL = DesignSpace.build(
    BOX.parameters,
    [{"x0": float(a), "x1": float(b)} for a, b in np.random.default_rng(3).uniform(size=(40, 2))],
)


def _request(agent, space, n: int, seed: int, count: int = 1) -> ProposalRequest:
    rng = np.random.default_rng(seed)
    belief = agent.init_belief(space, seed)
    points = (
        space.pool[rng.choice(len(space.pool), n, replace=False)]
        if space.is_pool
        else (rng.uniform(size=(n, space.frame_dim)))
    )
    for x in points:
        belief = agent.update(space, belief, x, float(-np.sum((x - 0.3) ** 2)))
    pending = np.zeros((0, space.frame_dim))
    excluded = np.zeros(len(space.pool), bool) if space.is_pool else None
    return ProposalRequest(
        space, belief, pending, count, PlanningBudget(), executor.planning_key(seed, n), excluded
    )


def _submit_together(planner: executor.PlannerThread, agent, requests) -> list:
    """Each request's proposal (or its ValueError), all submitted at once."""
    results: list = [None] * len(requests)

    def one(i: int) -> None:
        try:
            results[i] = planner.propose(agent, requests[i])
        except ValueError as err:
            results[i] = err

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(requests))]
    before = planner.submitted
    with planner.arriving():  # as requests reading their campaigns: batches wait for them
        for thread in threads:
            thread.start()
        while planner.submitted < before + len(requests) and any(t.is_alive() for t in threads):
            threading.Event().wait(0.001)
    for thread in threads:
        thread.join()
    return results


@pytest.mark.parametrize(
    ("agent", "space", "count"),
    [
        (GPExpectedImprovement(), BOX, 1),
        (GPExpectedImprovement(), BOX, 2),
        (GPExpectedImprovement(), POOL, 1),
        (GPThompson(), BOX, 1),
    ],
    ids=["ei-box", "ei-box-count2", "ei-pool", "thompson-box"],
)
def test_merged_proposals_equal_separate_ones(agent, space, count):
    requests = [_request(agent, space, 6, seed, count) for seed in range(4)]
    # the wait is long and the batch size exact, so all four land in one batch
    planner = executor.PlannerThread(merge=True, max_wait_s=120.0, max_batch=len(requests))
    merged = _submit_together(planner, agent, requests)
    assert list(planner.served) == [len(requests)]
    for request, proposal in zip(requests, merged, strict=True):
        alone = agent.propose(*request)
        np.testing.assert_array_equal(proposal.points, alone.points)
        if space.is_pool:
            np.testing.assert_array_equal(proposal.candidate_index, alone.candidate_index)
    assert not np.array_equal(merged[0].points, merged[1].points)  # distinct campaigns


def test_requests_of_different_shapes_are_not_merged():
    agent = GPExpectedImprovement()
    small, large = _request(agent, BOX, 5, 0), _request(agent, BOX, 9, 1)
    assert executor.shape_key(agent, small) != executor.shape_key(agent, large)
    planner = executor.PlannerThread(merge=True, max_wait_s=0.2, max_batch=2)
    _submit_together(planner, agent, [small, large])
    assert sorted(planner.served) == [1, 1]


def test_a_full_batch_is_served_without_waiting_out_the_bound():
    agent = GPExpectedImprovement()
    requests = [_request(agent, BOX, 3, seed) for seed in range(3)]
    planner = executor.PlannerThread(merge=True, max_wait_s=3600.0, max_batch=3)
    _submit_together(planner, agent, requests)  # would hang for an hour if the size were ignored
    assert list(planner.served) == [3]


@pytest.mark.parametrize("merge", [False, True])
def test_a_lone_request_is_served_alone(merge):
    agent = GPExpectedImprovement()
    planner = executor.PlannerThread(merge=merge, max_wait_s=0.02, max_batch=8)
    proposal = planner.propose(agent, _request(agent, BOX, 3, 0))
    assert proposal.points.shape == (1, 2)
    assert list(planner.served) == [1]


def test_a_batch_waits_only_while_a_request_is_arriving():
    agent = GPExpectedImprovement()
    first, second = _request(agent, BOX, 3, 0), _request(agent, BOX, 3, 1)
    planner = executor.PlannerThread(merge=True, max_wait_s=3600.0, max_batch=8)
    planner.propose(agent, first)  # nobody arriving: served at once despite the bound
    assert list(planner.served) == [1]
    threads = [
        threading.Thread(target=planner.propose, args=(agent, request))
        for request in (first, second)
    ]
    with planner.arriving():  # some request is still reading its campaign
        for thread in threads:
            thread.start()
            threading.Event().wait(0.2)
            assert thread.is_alive()  # its batch waits for the arriving one
    for thread in threads:
        thread.join()
    assert list(planner.served) == [1, 2]


def test_agents_without_propose_many_are_served_one_by_one():
    agent = RandomAgent()
    requests = [_request(agent, BOX, 3, seed) for seed in range(3)]
    planner = executor.PlannerThread(merge=True, max_wait_s=120.0, max_batch=3)
    _submit_together(planner, agent, requests)  # would wait two minutes if it were merged
    assert list(planner.served) == [1, 1, 1]


def test_a_failing_request_fails_alone():
    agent = GPExpectedImprovement()
    good = _request(agent, POOL, 6, 0)
    one_left = good._replace(key=executor.planning_key(1, 6), excluded=np.arange(40) > 0)
    nothing_left = good._replace(excluded=np.ones(40, bool))
    planner = executor.PlannerThread(merge=True, max_wait_s=120.0, max_batch=3)
    results = _submit_together(planner, agent, [good, one_left, nothing_left])
    assert isinstance(results[0], Proposal) and isinstance(results[1], Proposal)
    assert results[1].candidate_index.tolist() == [0]
    assert isinstance(results[2], ValueError)


def test_calls_from_many_threads_never_run_at_once():
    """Two XLA programs with batched LAPACK solves running at once can deadlock jaxlib's
    CPU thread pool; the planner thread must run one call at a time, in a thread of its own."""
    planner = executor.PlannerThread()
    running, overlap, where = [0], [0], set()
    lock = threading.Lock()
    solve = jax.jit(jax.vmap(lambda a, b: jax.scipy.linalg.solve_triangular(a, b, lower=True)))
    factors = jnp.tile(jnp.eye(8) * 2.0, (64, 1, 1))

    def work() -> float:
        with lock:
            running[0] += 1
            overlap[0] = max(overlap[0], running[0])
        where.add(threading.current_thread().name)
        value = float(jnp.sum(solve(factors, jnp.ones((64, 8, 2)))))
        with lock:
            running[0] -= 1
        return value

    results: list[float] = []
    threads = [
        threading.Thread(target=lambda: results.extend(planner.call(work) for _ in range(20)))
        for _ in range(6)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert results == [64 * 8 * 2 * 0.5] * 120
    assert overlap == [1] and where == {"basil-planner"}


def test_errors_reach_the_caller_and_nested_calls_run_inline():
    planner = executor.PlannerThread()
    with pytest.raises(ZeroDivisionError):
        planner.call(lambda: 1 / 0)
    assert planner.call(lambda: planner.call(lambda: 41) + 1) == 42  # would hang if queued


def test_a_stopped_planner_still_serves_later_calls():
    planner = executor.PlannerThread()
    assert planner.call(lambda: 1) == 1
    planner.stop()
    assert planner.call(lambda: 2) == 2


def test_warm_up_work_waits_until_no_request_does():
    planner = executor.PlannerThread()
    running, release, order = threading.Event(), threading.Event(), []

    def blocking():
        running.set()
        release.wait()

    busy = threading.Thread(target=planner.call, args=(blocking,))
    busy.start()
    running.wait()  # the planner thread holds the blocking call (an empty queue said so too
    # early: before the call was queued)
    warm = threading.Thread(target=lambda: planner.call(order.append, "warm-up", warm_up=True))
    warm.start()
    request = threading.Thread(target=lambda: planner.call(order.append, "request"))
    request.start()
    while len(planner._warm_ups) + len(planner._queue) < 2:
        threading.Event().wait(0.001)  # both queued behind the blocking call
    release.set()
    for thread in (busy, warm, request):
        thread.join()
    assert order == ["request", "warm-up"]


class _RecordingAgent(RandomAgent):
    """Random proposals through its own ``propose_many`` (so merged), recording each call
    as (batch size, observations in the belief)."""

    def __init__(self):
        self.calls: list[tuple[int, int]] = []

    def propose_many(self, requests):
        self.calls.append((len(requests), len(requests[0].belief["y"])))
        return [self.propose(*request) for request in requests]


@pytest.mark.parametrize("merge", [False, True])
def test_warm_up_plans_every_typical_shape_and_merged_batch_size(merge):
    agent = _RecordingAgent()
    executor.PlannerThread(merge).start_warm_up([agent]).join()
    sizes = [1, 2, 4, 8, 16, 32] if merge else [1]
    assert agent.calls == [(s, n) for n in executor.WARM_UP_OBSERVATIONS for s in sizes]


def test_the_compilation_cache_directory_gets_populated(tmp_path):
    from jax.experimental.compilation_cache import compilation_cache

    cache = tmp_path / "jax-cache"
    executor.configure_compilation_cache(cache)
    try:
        width = int(np.random.default_rng().integers(1000, 2000))  # a program no test compiled
        jax.jit(lambda v: jnp.sin(v) * 2.0)(jnp.ones(width)).block_until_ready()
        assert any(cache.iterdir())
    finally:  # later tests must not write into a deleted temporary folder
        compilation_cache.reset_cache()
        jax.config.update("jax_compilation_cache_dir", None)


def test_only_agents_with_their_own_propose_many_are_merged():
    assert executor.merges(GPExpectedImprovement()) and executor.merges(GPThompson())
    assert not executor.merges(RandomAgent())  # its default loop would only serialise


@pytest.mark.parametrize("seed", [0, 7, 2**32 - 1, 2**40 + 3, 2**63 - 1])
def test_planning_key_is_the_seed_and_version_folded_in(seed):
    """The compiled key is bit for bit the eager one, so seeded campaigns keep their plans."""
    for version in (0, 1, 10**6):
        eager = jax.random.fold_in(
            jax.random.fold_in(jax.random.key(seed % 2**32), seed // 2**32), version
        )
        np.testing.assert_array_equal(
            jax.random.key_data(executor.planning_key(seed, version)),
            jax.random.key_data(eager),
        )


def test_the_warm_up_freezes_what_is_alive_when_it_is_done():
    """Full garbage collections then no longer scan the loaded agents and their compiled
    planners (see ``executor.freeze_long_lived``); ``/metrics`` reports how many it froze."""
    alive = {"loaded before the warm-up": []}  # a dict is tracked by the collector
    assert any(o is alive for o in gc.get_objects())
    executor.PlannerThread().start_warm_up([_RecordingAgent()]).join()
    assert not any(o is alive for o in gc.get_objects())  # frozen: out of every generation
    frozen = metrics.PROCESS_REGISTRY.get_sample_value("basil_gc_frozen_objects")
    assert frozen == gc.get_freeze_count() > 0
