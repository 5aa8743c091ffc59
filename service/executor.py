"""The planner executor: the one place the service runs an agent's computations.

Every agent call of the process (proposals, belief updates, summaries) runs on one planner
thread, fed by a queue:
- one XLA program at a time: jaxlib's CPU LAPACK kernels can deadlock XLA's intra-op pool
  when two batched ones run at once (a server merging 32 GP proposals hung this way on 2
  cores; ``agents/cpu_linalg.py`` keeps batched solves off LAPACK, and this thread keeps
  programs from overlapping at all). On a machine of a few cores it costs little: the
  programs are small, and the request threads' Python holds the GIL anyway;
- merging: with ``merge`` on, the planner thread takes a proposal together with every
  queued one for the same agent and shape key (``shape_key``), waits at most ``max_wait_s``
  for more while other proposal requests are still reading their campaign (``arriving``;
  less once ``max_batch`` have joined), and serves them with one
  ``agent.propose_many`` call (one compiled search for all, where the agent supports it).
  Under load the queue fills while a batch is planned, so batches form without waiting.

It keeps compiled planners warm two more ways:
- a persistent JAX compilation cache under ``BASIL_DATA_DIR/jax-cache`` (thresholds lowered
  so the small programs of the GP agents are cached too), so a restart loads executables
  from disk instead of recompiling them;
- a warm-up thread, started with the app, that queues one dummy proposal per hosted agent
  on typical shapes; the planner thread serves it only when no request waits, and
  ``/readyz`` does not wait for it. When it is done it freezes the objects alive then
  (``freeze_long_lived``): the loaded agents and their compiled planners, about 600,000
  objects, which every full garbage collection would otherwise scan again, holding the GIL
  for 0.3 s (a p99 spike for every request in flight).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import gc
import logging
import threading
import time
from collections.abc import Callable, Hashable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import jax
import numpy as np

from agents.base import Agent, Belief, PlanningBudget, Proposal, ProposalRequest
from agents.space import DesignSpace
from service import metrics

log = logging.getLogger("basil.executor")

MAX_WAIT_S = 0.002
MAX_BATCH = 32
WARM_UP_OBSERVATIONS = (4, 12, 24)  # GP data buckets of 8, 16 and 32 rows

T = TypeVar("T")


@jax.jit
def _key_of(low: jax.Array, high: jax.Array, version: jax.Array) -> jax.Array:
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(low), high), version)


def planning_key(seed: int, version: int) -> jax.Array:
    """A seeded campaign plans reproducibly: the key depends on its seed and version only.
    One compiled call: the three eager ops it replaces cost 6% of the server's CPU under
    load (py-spy)."""
    return _key_of(np.uint32(seed % 2**32), np.uint32(seed // 2**32), np.uint32(version))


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
    default loop is the same as serving the requests one by one."""
    return type(agent).propose_many is not Agent.propose_many


class _Work:
    """One queued call: a plain function, or a proposal (``agent`` and ``request`` set)."""

    def __init__(
        self,
        fn: Callable[[], Any] | None = None,
        agent: Agent | None = None,
        request: ProposalRequest | None = None,
        merge_key: Hashable | None = None,
        warm_up: bool = False,
    ):
        self.fn, self.agent, self.request, self.merge_key = fn, agent, request, merge_key
        self.warm_up = warm_up  # served only when no request waits
        self.result: Any = None
        self.error: BaseException | None = None
        self.done = threading.Event()

    def finish(self, result: Any) -> None:
        if isinstance(result, BaseException):
            self.error = result
        else:
            self.result = result
        self.done.set()


class PlannerThread:
    """Runs queued agent calls one at a time, in order, on its own thread (started on first
    use); with ``merge`` on, same-shape proposals of merging agents are served together.
    ``served`` keeps the sizes of the last proposal batches, for tests and diagnostics."""

    def __init__(
        self, merge: bool = False, max_wait_s: float = MAX_WAIT_S, max_batch: int = MAX_BATCH
    ):
        self.merge = merge
        self.max_wait_s = max_wait_s
        self.max_batch = max_batch
        self.served: collections.deque[int] = collections.deque(maxlen=64)
        self._queue: collections.deque[_Work] = collections.deque()
        self._arriving = 0  # proposals announced (``arriving``) and not yet queued
        self._gathering = False  # the planner thread waits for a batch to fill
        self.submitted = 0  # calls queued so far, for tests and diagnostics
        self._warm_ups: collections.deque[_Work] = collections.deque()
        self._lock = threading.Condition()
        self._thread: threading.Thread | None = None
        self._warm_up: threading.Thread | None = None
        self._stopping = threading.Event()

    # --- the request side ---------------------------------------------------------------
    def call(self, fn: Callable[..., T], *args: Any, warm_up: bool = False) -> T:
        """``fn(*args)`` on the planner thread; its result or its exception."""
        return self._submit(_Work(fn=functools.partial(fn, *args), warm_up=warm_up))

    def propose(self, agent: Agent, request: ProposalRequest) -> Proposal:
        key = shape_key(agent, request) if self.merge and merges(agent) else None
        return self._submit(_Work(agent=agent, request=request, merge_key=key))

    @contextlib.contextmanager
    def arriving(self) -> Iterator[None]:
        """Around a request's work before its proposal is queued (reading the campaign):
        a batch waits for more only while some request is on its way, so a lone request
        does not wait at all."""
        with self._lock:
            self._arriving += 1
        try:
            yield
        finally:
            with self._lock:
                self._arriving -= 1
                # Only a gathering batch cares; waking the idle planner thread on every
                # request cost a GIL hand-over each (13% of a server's busy samples).
                if self._gathering:
                    self._lock.notify_all()

    def _submit(self, work: _Work) -> Any:
        if threading.current_thread() is self._thread:  # a call from inside a call
            self._serve([work])
        else:
            with self._lock:
                if self._thread is None:  # first use, or stopped
                    self._thread = threading.Thread(
                        target=self._loop, name="basil-planner", daemon=True
                    )
                    self._thread.start()
                (self._warm_ups if work.warm_up else self._queue).append(work)
                self.submitted += 1
                self._lock.notify_all()
            work.done.wait()
        if work.error is not None:
            raise work.error
        return work.result

    # --- the planner thread -------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._lock:
                while not (self._queue or self._warm_ups):
                    if self._stopping.is_set():
                        self._thread = None  # a later call starts a new one
                        return
                    self._lock.wait()
                batch = self._next_batch() if self._queue else [self._warm_ups.popleft()]
            self._serve(batch)

    def _next_batch(self) -> list[_Work]:
        """The oldest queued call, with the queued proposals it can be merged with; called
        with the lock held (the wait releases it, so requests keep arriving)."""
        first = self._queue.popleft()
        if first.merge_key is None:
            return [first]
        batch = [first]
        deadline = time.monotonic() + self.max_wait_s
        while True:
            for work in [w for w in self._queue if w.merge_key == first.merge_key]:
                if len(batch) == self.max_batch:
                    break
                self._queue.remove(work)
                batch.append(work)
            remaining = deadline - time.monotonic()
            if len(batch) == self.max_batch or remaining <= 0 or not self._arriving:
                return batch
            self._gathering = True
            self._lock.wait(remaining)
            self._gathering = False

    def _serve(self, batch: list[_Work]) -> None:
        if batch[0].fn is not None:
            try:
                batch[0].finish(batch[0].fn())
            except BaseException as err:  # handed to the waiting request thread
                batch[0].finish(err)
            return
        agent = batch[0].agent
        results = _run(agent, [w.request for w in batch])
        self.served.append(len(batch))
        for work, result in zip(batch, results, strict=True):
            work.finish(result)

    # --- warm-up ------------------------------------------------------------------------
    def start_warm_up(self, agents: Iterable[Agent]) -> threading.Thread:
        self._warm_up = threading.Thread(
            target=self._run_warm_up, args=(list(agents),), name="basil-warm-up", daemon=True
        )
        self._warm_up.start()
        return self._warm_up

    def _run_warm_up(self, agents: list[Agent]) -> None:
        """The warm-up thread; ``basil_warm_up_running`` is 1 while it runs."""
        metrics.WARM_UP.set(1)
        try:
            self._warm_up_all(agents)
            freeze_long_lived()
        finally:
            metrics.WARM_UP.set(0)

    def _warm_up_all(self, agents: list[Agent]) -> None:
        """One proposal per agent and shape; with merging on, also the merged batch sizes
        a merging agent compiles for (powers of two up to ``max_batch``)."""
        for agent, request in warm_up_requests(agents, self):
            sizes = [1]
            if self.merge and merges(agent):
                sizes += [1 << k for k in range(1, self.max_batch.bit_length())]
            for size in sizes:
                if self._stopping.is_set():
                    return
                try:
                    self.call(agent.propose_many, [request] * size, warm_up=True)
                except Exception:
                    log.exception("warm-up of agent %s failed", agent.id)

    def stop(self) -> None:
        """Ends the warm-up, then the thread once the queue is empty; a later call starts
        a new thread."""
        self._stopping.set()
        if self._warm_up is not None:
            self._warm_up.join()
        with self._lock:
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


def warm_up_requests(
    agents: Iterable[Agent], planner: PlannerThread
) -> Iterable[tuple[Agent, ProposalRequest]]:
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
            belief = planner.call(agent.init_belief, space, 0, warm_up=True)
            for x in rng.uniform(size=(n, space.frame_dim)):
                y = float(-np.sum((x - 0.3) ** 2))
                belief = planner.call(agent.update, space, belief, x, y, warm_up=True)
            pending = np.zeros((0, space.frame_dim))
            yield (
                agent,
                ProposalRequest(
                    space, belief, pending, 1, PlanningBudget(), planning_key(0, n), None
                ),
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


_planner = PlannerThread()


def freeze_long_lived() -> None:
    """Collect the garbage, then move every object still alive out of the cyclic garbage
    collector's sight for good (``gc.freeze``): later collections scan only what came after.
    The frozen objects are still freed by reference counting; one that later dies in a
    reference cycle is not reclaimed, which costs little for objects that live as long as
    the process anyway."""
    gc.collect()
    gc.freeze()


def start(cache_dir: Path, merge: bool, warm_up: Iterable[Agent] = ()) -> PlannerThread:
    """Called from the app lifespan: cache, merging, and warm-up of the ``warm_up`` agents.
    Calls still queued on the previous planner thread are served by it."""
    global _planner
    configure_compilation_cache(cache_dir)
    _planner = PlannerThread(merge)
    _planner.start_warm_up(warm_up)
    return _planner


def stop() -> None:
    _planner.stop()


def run(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` on the planner thread: every agent computation outside ``plan``
    (belief updates, summaries) goes through here."""
    return _planner.call(fn, *args)


def arriving() -> contextlib.AbstractContextManager[None]:
    """Announces a proposal request before it reads what it plans from (see
    ``PlannerThread.arriving``)."""
    return _planner.arriving()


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
    proposal = _planner.propose(agent, request)
    points = np.asarray(proposal.points, dtype=float)
    if points.shape != (count, space.frame_dim):
        raise RuntimeError(f"agent {agent.id} returned points of shape {points.shape}")
    if not space.is_pool:
        return Proposal(points)
    index = np.asarray(proposal.candidate_index, dtype=int)
    if len(set(index.tolist())) != count or (excluded is not None and excluded[index].any()):
        raise RuntimeError(f"agent {agent.id} proposed a used or repeated pool candidate")
    return Proposal(points, index)
