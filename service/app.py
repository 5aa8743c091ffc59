"""The ASGI app: ``service.app:create_app``."""

from __future__ import annotations

import contextlib
import logging

import anyio.to_thread
from fastapi import FastAPI, Response
from fastapi.middleware.cors import CORSMiddleware
from fastapi.routing import APIRoute

from agents import registry
from service import errors, executor, metrics
from service.api import ui
from service.api.deps import Runtime
from service.api.routes import router
from service.db import Database, upgrade
from service.errors import Problem
from service.jobs import InProcessWorker
from service.middleware import BodyLimit
from service.schemas import Health
from service.security import Authenticator, FailureLimiter, ensure_admin_key
from service.settings import Settings

log = logging.getLogger("basil")


def _operation_id(route: APIRoute) -> str:
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def create_app(settings: Settings | None = None, *, migrate: bool = True) -> FastAPI:
    settings = settings or Settings()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        if migrate:
            upgrade(settings.url)
        runtime = app.state.runtime = _runtime(settings)
        # With 32 requests on 32 threads, the thread holding SQLite's write lock waited for
        # the GIL behind the others: capped at 4 or 8, a 32-client load ran 1.06-1.25x faster.
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.request_threads
        app.state.metrics = metrics.app_registry(runtime.db)
        metrics.listen_to_jax()
        metrics.time_gc()
        hosted = [registry.get_agent(a) for a in registry.agent_ids()] if settings.warm_up else []
        executor.start(settings.jax_cache_dir, settings.merge_proposals, warm_up=hosted)
        if runtime.worker is not None:
            runtime.worker.start()
        try:
            yield
        finally:
            if runtime.worker is not None:
                runtime.worker.stop()
            executor.stop()
            runtime.db.dispose()

    app = FastAPI(
        title="Basil",
        version="0.1.0",
        lifespan=lifespan,
        summary="Bayes-adaptive experiment design for self-driving laboratories",
        generate_unique_id_function=_operation_id,
    )
    errors.install(app)
    app.include_router(router)
    ui.install(app)

    @app.get("/healthz", response_model=Health, tags=["health"])
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", response_model=Health, tags=["health"], responses={503: errors_503})
    def readyz() -> dict[str, str]:
        try:
            app.state.runtime.db.ping()
        except Exception:
            raise Problem(503, "database-unavailable", "the database does not answer") from None
        return {"status": "ready"}

    @app.get("/metrics", include_in_schema=False)
    def prometheus_metrics() -> Response:
        """Prometheus text format; not part of the REST contract (openapi.yaml)."""
        return Response(metrics.render(app.state.metrics), media_type=metrics.CONTENT_TYPE)

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["*"],
        )
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(metrics.RequestTimer)  # outermost: times 413s and CORS answers too
    return app


errors_503 = {"description": "problem details", "content": {"application/problem+json": {}}}


def _runtime(settings: Settings) -> Runtime:
    db = Database.from_url(settings.url)
    configured = settings.admin_key.get_secret_value() if settings.admin_key else None
    with db.write() as session:
        generated = ensure_admin_key(session, configured)
    if generated is not None:
        # Printed once, never logged: the only place this key is ever shown.
        print(f"basil: generated admin key (shown once, stored hashed): {generated}", flush=True)
    worker = None if settings.uses_procrastinate else InProcessWorker(db, settings.job_poll_s)
    return Runtime(
        settings=settings,
        db=db,
        auth=Authenticator(configured, settings.auth_cache_s),
        limiter=FailureLimiter(settings.auth_failure_burst, settings.auth_failure_refill_per_s),
        worker=worker,
    )
