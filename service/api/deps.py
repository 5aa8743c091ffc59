"""Typed dependencies shared by the routers: the runtime, the caller and its scopes."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Header, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service import idempotency
from service.db import Database
from service.errors import PROBLEM_JSON, Problem
from service.jobs import InProcessWorker
from service.schemas import DEFAULT_LIMIT, MAX_LIMIT
from service.security import Authenticator, FailureLimiter, Principal
from service.settings import Settings


@dataclass
class Runtime:
    settings: Settings
    db: Database
    auth: Authenticator
    limiter: FailureLimiter
    worker: InProcessWorker | None


async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
_bearer = HTTPBearer(auto_error=False, description="an API key: `Authorization: Bearer <key>`")

# The dependencies run on the event loop (a sync one costs a hop to the thread pool, three
# per request); only verifying a key not seen lately, which reads the database and runs
# argon2, goes to the pool.


async def _principal(request: Request, token: str | None) -> Principal:
    runtime = request.app.state.runtime
    _admit(request, runtime)
    principal = runtime.auth.remembered(token) if token else None
    if principal is None and token:
        principal = await run_in_threadpool(runtime.auth.authenticate, runtime.db, token)
    return _accepted(request, runtime, principal)


def authenticate(request: Request, runtime: Runtime, token: str | None) -> Principal:
    """The caller of ``token`` (a bearer key from a header or the dashboard's cookie), under
    the failed-authentication rate limit; raises 429 or 401 problems."""
    _admit(request, runtime)
    principal = runtime.auth.authenticate(runtime.db, token) if token else None
    return _accepted(request, runtime, principal)


def _address(request: Request) -> str:
    return request.client.host if request.client else "unknown"


def _admit(request: Request, runtime: Runtime) -> None:
    wait = runtime.limiter.retry_after(_address(request))
    if wait is not None:
        raise Problem(
            429,
            "too-many-failed-authentications",
            "too many failed authentications from this address; wait and retry",
            headers={"Retry-After": str(wait)},
        )


def _accepted(request: Request, runtime: Runtime, principal: Principal | None) -> Principal:
    if principal is None:
        runtime.limiter.fail(_address(request))
        raise Problem(
            401,
            "unauthorized",
            "send a valid API key as 'Authorization: Bearer <key>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return principal


def require(scope: str) -> Callable[..., Awaitable[Principal]]:
    # It reads the credentials and the runtime itself: FastAPI solves each dependency per
    # request, and a get_principal and get_runtime under it were two solves more.
    async def check(
        request: Request,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    ) -> Principal:
        principal = await _principal(request, credentials.credentials if credentials else None)
        if not principal.allows(scope):
            raise Problem(403, "missing-scope", f"this key lacks the {scope!r} scope")
        return principal

    return check


Reader = Annotated[Principal, Depends(require("read"))]
Proposer = Annotated[Principal, Depends(require("propose"))]
Observer = Annotated[Principal, Depends(require("observe"))]
Admin = Annotated[Principal, Depends(require("admin"))]
IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=255,
        description="repeat-safe retries: same key + same body "
        "-> the first response, nothing changed",
    ),
]


async def limit_param(limit: int = DEFAULT_LIMIT) -> int:
    if not 1 <= limit <= MAX_LIMIT:
        raise Problem(
            422, "invalid-limit", f"limit: must be between 1 and {MAX_LIMIT}", field="limit"
        )
    return limit


Limit = Annotated[int, Depends(limit_param)]


def idempotent(
    runtime: Runtime,
    principal: Principal,
    request: Request,
    key: str | None,
    body: Any,
    action: Callable[..., dict[str, Any]],
    status: int,
) -> JSONResponse:
    """Run ``action(claim)`` under the caller's Idempotency-Key (if any)."""
    print_ = idempotency.fingerprint(request.method, request.url.path, body.model_dump_json())
    code, out = idempotency.run(runtime.db, principal.key_id, key, print_, action, status)
    media = PROBLEM_JSON if code >= 400 else "application/json"
    return JSONResponse(out, status_code=code, media_type=media)
