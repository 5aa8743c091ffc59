"""``Idempotency-Key``: the first response to a request is stored with the write it made,
in the same transaction; a repeat with the same key and body gets it back unchanged, a
repeat while the first is still running gets 409 with ``Retry-After``.

A request first claims the key with a lease (committed on its own); a process that dies
holding a lease leaves it to expire, and a later repeat takes the key over."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from datetime import timedelta
from typing import Any

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.campaigns import Finish
from service.db import Database
from service.errors import Problem
from service.models import IdempotencyRecord, new_id, utcnow

LEASE = timedelta(seconds=60)
RETRY_AFTER_S = 1


def fingerprint(method: str, path: str, body: str) -> str:
    return hashlib.sha256(f"{method} {path}\n{body}".encode()).hexdigest()


def _in_flight() -> Problem:
    return Problem(
        409,
        "request-in-flight",
        "a request with this Idempotency-Key is still being processed; retry",
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )


def _claim(db: Database, scope: str, key: str, print_: str, owner: str):
    """None when claimed; (status, body) of the stored first response otherwise."""
    try:
        with db.write() as session:
            record = session.get(IdempotencyRecord, (scope, key), with_for_update=True)
            now = utcnow()
            if record is None:
                session.add(
                    IdempotencyRecord(
                        scope=scope,
                        key=key,
                        fingerprint=print_,
                        owner=owner,
                        lease_until=now + LEASE,
                    )
                )
                return None
            if record.fingerprint != print_:
                raise Problem(
                    422,
                    "idempotency-key-reused",
                    "Idempotency-Key: this key was used with a different request",
                    field="Idempotency-Key",
                )
            if record.response_status is not None:
                return record.response_status, record.response_body
            if record.lease_until is not None and record.lease_until > now:
                raise _in_flight()
            record.owner, record.lease_until = owner, now + LEASE
            return None
    except IntegrityError:  # a concurrent first request inserted the key just now
        raise _in_flight() from None


def _finisher(scope: str, key: str, owner: str) -> Finish:
    def finish(session: Session, status: int, body: dict[str, Any]) -> None:
        record = session.get(IdempotencyRecord, (scope, key), with_for_update=True)
        if record is None or record.owner != owner:
            raise _in_flight()  # our lease expired and a repeat took over: roll back
        record.response_status, record.response_body, record.lease_until = status, body, None

    return finish


def run(
    db: Database,
    scope: str,
    key: str | None,
    print_: str,
    action: Callable[[Finish | None], dict[str, Any]],
    status: int,
) -> tuple[int, dict[str, Any]]:
    """Run ``action`` at most once per (scope, key); returns (status, body)."""
    if key is None:
        return status, action(None)
    if not 1 <= len(key) <= 255:
        raise Problem(
            422,
            "invalid-idempotency-key",
            "Idempotency-Key: must be 1 to 255 characters",
            field="Idempotency-Key",
        )
    owner = new_id()
    stored = _claim(db, scope, key, print_, owner)
    if stored is not None:
        return stored
    try:
        return status, action(_finisher(scope, key, owner))
    except Problem as problem:
        if problem.status in (409, 422, 404, 403) and problem.slug != "request-in-flight":
            _remember(db, scope, key, owner, problem)
        else:
            _release(db, scope, key, owner)
        raise
    except BaseException:
        _release(db, scope, key, owner)
        raise


def _remember(db: Database, scope: str, key: str, owner: str, problem: Problem) -> None:
    """A rejected request is answered the same way when repeated."""
    with db.write() as session:
        record = session.get(IdempotencyRecord, (scope, key), with_for_update=True)
        if record is not None and record.owner == owner:
            record.response_status, record.response_body = problem.status, problem.body()
            record.lease_until = None


def _release(db: Database, scope: str, key: str, owner: str) -> None:
    with db.write() as session:
        record = session.get(IdempotencyRecord, (scope, key), with_for_update=True)
        if record is not None and record.owner == owner and record.response_status is None:
            session.delete(record)
