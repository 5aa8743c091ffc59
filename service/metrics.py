"""Prometheus metrics, served at ``/metrics``.

The counters and histograms live in one process-wide registry: every app built in a process
(tests build several) adds to the same series, and a ``basil serve --workers N`` deployment
exposes one set per process (scrape each, or run one process per container; prometheus-client's
multiprocess mode is not used). The job-queue gauges are not kept in memory: they are computed
from the ``jobs`` table at each scrape, so every process reports the same, database-wide, queue.

Compilations come from JAX's own monitoring events (one ``backend_compile`` duration event per
XLA compilation, whatever triggered it), so they count real compilations, including those of
planners run outside the executor; persistent-cache hits are counted apart.
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Iterator

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.db import Database
from service.models import Job, utcnow

CONTENT_TYPE = CONTENT_TYPE_LATEST
PROCESS_REGISTRY = CollectorRegistry(auto_describe=True)
UNMATCHED = "<unmatched>"  # one label for every path no route matched (no cardinality blow-up)

REQUEST_SECONDS = Histogram(
    "basil_http_request_duration_seconds",
    "HTTP request latency by route template",
    ["method", "route", "status"],
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
    registry=PROCESS_REGISTRY,
)
PLANNER_SECONDS = Histogram(
    "basil_planner_duration_seconds",
    "wall time of one planner call in the executor",
    ["agent"],
    buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
    registry=PROCESS_REGISTRY,
)
PLANNER_BATCH = Histogram(
    "basil_planner_batch_size",
    "experiments planned by one planner call",
    ["agent"],
    buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256, 1024),
    registry=PROCESS_REGISTRY,
)
COMPILATIONS = Counter(
    "basil_jax_compilations",
    "XLA compilations in this process (JAX backend_compile events)",
    registry=PROCESS_REGISTRY,
)
COMPILE_SECONDS = Counter(
    "basil_jax_compile_seconds",
    "time spent in XLA compilation in this process",
    registry=PROCESS_REGISTRY,
)
COMPILE_CACHE_HITS = Counter(
    "basil_jax_compilation_cache_hits",
    "compilations answered by the persistent JAX compilation cache",
    registry=PROCESS_REGISTRY,
)
OBSERVATIONS = Counter(
    "basil_observations_ingested",
    "observations appended to the log (not counting idempotent replays)",
    ["outcome"],
    registry=PROCESS_REGISTRY,
)

WARM_UP = Gauge(
    "basil_warm_up_running",
    "1 while the planner warm-up is still compiling the hosted agents, else 0",
    registry=PROCESS_REGISTRY,
)

GC_PAUSE = Histogram(
    "basil_gc_pause_seconds",
    "cyclic garbage collections by generation; the GIL is held, so every request waits",
    ["generation"],
    buckets=(0.0005, 0.002, 0.01, 0.05, 0.1, 0.25, 0.5, 1),
    registry=PROCESS_REGISTRY,
)
GC_FROZEN = Gauge(
    "basil_gc_frozen_objects",
    "objects the warm-up moved out of the garbage collector's sight (gc.freeze)",
    registry=PROCESS_REGISTRY,
)
GC_FROZEN.set_function(gc.get_freeze_count)

_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_listening = False
_listening_lock = threading.Lock()


def _on_duration(event: str, seconds: float, **_: object) -> None:
    if event == _BACKEND_COMPILE_EVENT:
        COMPILATIONS.inc()
        COMPILE_SECONDS.inc(seconds)


def _on_event(event: str, **_: object) -> None:
    if event == _CACHE_HIT_EVENT:
        COMPILE_CACHE_HITS.inc()


def listen_to_jax() -> None:
    """Feed the compilation counters from JAX's monitoring events (once per process)."""
    global _listening
    with _listening_lock:
        if _listening:
            return
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _listening = True


_gc_pauses = tuple(GC_PAUSE.labels(str(g)) for g in range(3))
_gc_started = 0.0
_timing_gc = False


def _on_gc(phase: str, info: dict) -> None:
    global _gc_started
    if phase == "start":
        _gc_started = time.perf_counter()
    else:
        _gc_pauses[info["generation"]].observe(time.perf_counter() - _gc_started)


def time_gc() -> None:
    """Feed ``basil_gc_pause_seconds`` from the collector's callbacks (once per process)."""
    global _timing_gc
    with _listening_lock:
        if not _timing_gc:
            gc.callbacks.append(_on_gc)
            _timing_gc = True


def observe_plan(agent_id: str, count: int, seconds: float) -> None:
    PLANNER_SECONDS.labels(agent_id).observe(seconds)
    PLANNER_BATCH.labels(agent_id).observe(count)


def count_observations(completed: int, failed: int) -> None:
    if completed:
        OBSERVATIONS.labels("completed").inc(completed)
    if failed:
        OBSERVATIONS.labels("failed").inc(failed)


class JobQueueCollector(Collector):
    """Queue depth and the age of the oldest job per status, read from ``jobs`` at scrape."""

    WAITING = ("queued", "running")

    def __init__(self, db: Database):
        self._db = db

    def collect(self) -> Iterator[GaugeMetricFamily]:
        depth = GaugeMetricFamily("basil_jobs", "jobs by status", labels=["status"])
        age = GaugeMetricFamily(
            "basil_job_oldest_age_seconds",
            "age of the oldest job in each status (0 when none)",
            labels=["status"],
        )
        with self._db.read() as session:
            rows = session.execute(
                select(Job.status, func.count(), func.min(Job.created_at))
                .where(Job.status.in_(self.WAITING))
                .group_by(Job.status)
            ).all()
        found = {status: (n, oldest) for status, n, oldest in rows}
        now = utcnow()
        for status in self.WAITING:
            n, oldest = found.get(status, (0, None))
            depth.add_metric([status], n)
            if oldest is not None and oldest.tzinfo is None:  # SQLite aggregates lose the zone
                oldest = oldest.replace(tzinfo=now.tzinfo)
            age.add_metric([status], (now - oldest).total_seconds() if oldest else 0.0)
        yield depth
        yield age


def app_registry(db: Database) -> CollectorRegistry:
    """The process-wide series plus this app's database-backed gauges."""
    registry = CollectorRegistry(auto_describe=False)
    for collector in (
        REQUEST_SECONDS,
        PLANNER_SECONDS,
        PLANNER_BATCH,
        COMPILATIONS,
        COMPILE_SECONDS,
        COMPILE_CACHE_HITS,
        OBSERVATIONS,
        WARM_UP,
        GC_PAUSE,
        GC_FROZEN,
    ):
        registry.register(collector)
    registry.register(JobQueueCollector(db))
    return registry


def render(registry: CollectorRegistry) -> bytes:
    return generate_latest(registry)


class RequestTimer:
    """ASGI middleware: one latency observation per request, labelled with the route
    template FastAPI matched (``/v1/campaigns/{campaign_id}``), never the raw path."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or UNMATCHED
            REQUEST_SECONDS.labels(scope["method"], template, str(status)).observe(
                time.perf_counter() - start
            )
