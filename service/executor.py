"""The planner executor: the one place the service calls an agent's planner.

It keeps compiled planners warm three ways:
- a persistent JAX compilation cache under ``BASIL_DATA_DIR/jax-cache`` (thresholds lowered
  so the small programs of the GP agents are cached too), so a restart loads executables
  from disk instead of recompiling them;
- a warm-up thread, started with the app, that runs one dummy proposal per hosted agent on
  typical shapes; ``/readyz`` does not wait for it (a request meanwhile compiles what it
  needs itself, as it would without warm-up);
- merging: concurrent requests for the same agent and the same shape key are collected for
  a bounded wait (``MAX_WAIT_S``, or until ``MAX_BATCH`` requests) and served by one
  ``agent.propose_many`` call, which vmaps where the agent supports it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Hashable, Iterable
from pathlib import Path

import jax
import numpy as np

from agents.base import Agent, Belief, PlanningBudget, Proposal, ProposalRequest
from agents.space import DesignSpace
from service import metrics

log = logging.getLogger("basil.executor")

MAX_WAIT_S = 0.005
MAX_BATCH = 32
WARM_UP_OBSERVATIONS = (4, 12, 24)  # GP data buckets of 8, 16 and 32 rows


def planning_key(seed: int, version: int) -> jax.Array:
    """A seeded campaign plans reproducibly: the key depends on its seed and version only."""
    key = jax.random.key(seed % 2**32)
    return jax.random.fold_in(jax.random.fold_in(key, seed // 2**32), version)


def shape_key(agent: Agent, request: ProposalRequest) -> Hashable:
    """Requests with equal keys have equally shaped inputs, so one vmapped call can serve
    them: the agent, the space's layout, the batch and pending sizes, the belief's array
    shapes and the budget."""
    space = request.space
    return (
        agent.id,
        space.frame_dim,
        len(space.pool) if space.is_pool else None,
        request.count,
        np.shape(request.pending),
        tuple(sorted((name, np.shape(value)) for name, value in request.belief.items())),
        request.budget,
    )


def merges(agent: Agent) -> bool:
    """Only agents with their own ``propose_many`` gain from merging; for the others the
    default loop would only serialise requests that threads can run side by side."""
    return type(agent).propose_many is not Agent.propose_many


class _Batch:
    def __init__(self) -> None:
        self.requests: list[ProposalRequest] = []
        self.results: list[Proposal | BaseException] = []
        self.requested_waits: list[float] = []  # timeouts the leader waited with, for tests
        self.closed = False
        self.done = threading.Event()


class Merger:
    """Collects concurrent requests per shape key. The first request of a batch leads: it
    waits at most ``max_wait_s`` (less once ``max_batch`` requests have joined), closes the
    batch and runs it; the others block until their result is in."""

    def __init__(self, max_wait_s: float = MAX_WAIT_S, max_batch: int = MAX_BATCH):
        self.max_wait_s = max_wait_s
        self.max_batch = max_batch
        self._open: dict[Hashable, _Batch] = {}
        self._lock = threading.Condition()
        self.served: list[_Batch] = []  # the last few batches, for tests and diagnostics

    def submit(self, agent: Agent, request: ProposalRequest) -> Proposal:
        key = shape_key(agent, request)
        with self._lock:
            batch = self._open.get(key)
            leader = batch is None
            if leader:
                batch = self._open[key] = _Batch()
            slot = len(batch.requests)
            batch.requests.append(request)
            if len(batch.requests) >= self.max_batch:
                self._close(key, batch)
            if leader:
                deadline = time.monotonic() + self.max_wait_s
                while not batch.closed:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        self._close(key, batch)
                        break
                    batch.requested_waits.append(remaining)
                    self._lock.wait(remaining)
        if leader:
            batch.results = _run(agent, batch.requests)
            batch.done.set()
            with self._lock:
                self.served = [*self.served[-63:], batch]
        else:
            batch.done.wait()
        result = batch.results[slot]
        if isinstance(result, BaseException):
            raise result
        return result

    def _close(self, key: Hashable, batch: _Batch) -> None:
        batch.closed = True
        if self._open.get(key) is batch:
            del self._open[key]
        self._lock.notify_all()


def _run(agent: Agent, requests: list[ProposalRequest]) -> list[Proposal | BaseException]:
    """One ``propose_many`` call; if it fails, each request alone, so one bad request (an
    exhausted pool, say) fails only itself."""
    start = time.perf_counter()
    try:
        proposals: list[Proposal | BaseException] = list(agent.propose_many(requests))
    except Exception as err:
        if len(requests) == 1:
            return [err]
        proposals = []
        for request in requests:
            try:
                proposals.append(agent.propose(*request))
            except Exception as single_err:
                proposals.append(single_err)
    metrics.observe_plan(agent.id, sum(r.count for r in requests), time.perf_counter() - start)
    return proposals


class Executor:
    """Process-wide planner front end; with ``merge`` off (or an agent that does not merge)
    it calls ``agent.propose`` directly."""

    def __init__(self, merge: bool = False, merger: Merger | None = None):
        self.merge = merge
        self.merger = merger or Merger()
        self._warm_up: threading.Thread | None = None
        self._stopping = threading.Event()

    def propose(self, agent: Agent, request: ProposalRequest) -> Proposal:
        if self.merge and merges(agent):
            return self.merger.submit(agent, request)
        start = time.perf_counter()
        proposal = agent.propose(*request)
        metrics.observe_plan(agent.id, request.count, time.perf_counter() - start)
        return proposal

    def start_warm_up(self, agents: Iterable[Agent]) -> threading.Thread:
        self._warm_up = threading.Thread(
            target=self._run_warm_up, args=(list(agents),), name="basil-warm-up", daemon=True
        )
        self._warm_up.start()
        return self._warm_up

    def _run_warm_up(self, agents: list[Agent]) -> None:
        for agent, request in warm_up_requests(agents):
            if self._stopping.is_set():
                return
            try:
                self.propose(agent, request)
            except Exception:
                log.exception("warm-up of agent %s failed", agent.id)

    def stop(self) -> None:
        self._stopping.set()
        if self._warm_up is not None:
            self._warm_up.join()


def warm_up_requests(agents: Iterable[Agent]) -> Iterable[tuple[Agent, ProposalRequest]]:
    """One single proposal per agent and typical shape: a 2-D box campaign holding 4, 12
    and 24 observations of a smooth function, nothing pending. (Merged batches of other
    sizes compile on first use and are then kept by the persistent cache.)"""
    space = DesignSpace.build(
        [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0} for i in range(2)]
    )
    rng = np.random.default_rng(0)
    for agent in agents:
        if agent.unsupported_reason(space) is not None:
            continue
        for n in WARM_UP_OBSERVATIONS:
            belief = agent.init_belief(space, 0)
            for x in rng.uniform(size=(n, space.frame_dim)):
                belief = agent.update(space, belief, x, float(-np.sum((x - 0.3) ** 2)))
            pending = np.zeros((0, space.frame_dim))
            yield agent, ProposalRequest(
                space, belief, pending, 1, PlanningBudget(), planning_key(0, n), None
            )


def configure_compilation_cache(directory: Path) -> None:
    """Persist every compiled executable under ``directory`` (the default thresholds skip
    programs compiled in under a second, i.e. all of ours)."""
    from jax.experimental.compilation_cache import compilation_cache

    directory.mkdir(parents=True, exist_ok=True)
    compilation_cache.reset_cache()  # a process-wide cache already in use points elsewhere
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_executor = Executor()


def start(cache_dir: Path, merge: bool, warm_up: Iterable[Agent] = ()) -> Executor:
    """Called from the app lifespan: cache, merging, and warm-up of the ``warm_up`` agents."""
    global _executor
    configure_compilation_cache(cache_dir)
    _executor = Executor(merge)
    _executor.start_warm_up(warm_up)
    return _executor


def stop() -> None:
    _executor.stop()


def plan(
    agent: Agent,
    space: DesignSpace,
    belief: Belief,
    pending: np.ndarray,
    count: int,
    budget: PlanningBudget,
    key: jax.Array,
    excluded: np.ndarray | None,
) -> Proposal:
    """``count`` experiments planned around ``pending`` [P, frame_dim]; for a pool,
    ``excluded`` [N] marks measured and pending candidates."""
    request = ProposalRequest(space, belief, pending, count, budget, key, excluded)
    proposal = _executor.propose(agent, request)
    points = np.asarray(proposal.points, dtype=float)
    if points.shape != (count, space.frame_dim):
        raise RuntimeError(f"agent {agent.id} returned points of shape {points.shape}")
    if not space.is_pool:
        return Proposal(points)
    index = np.asarray(proposal.candidate_index, dtype=int)
    if len(set(index.tolist())) != count or (excluded is not None and excluded[index].any()):
        raise RuntimeError(f"agent {agent.id} proposed a used or repeated pool candidate")
    return Proposal(points, index)
