"""``Idempotency-Key``: the first response to a request is stored with the write it made,
in the same transaction, so a key is taken exactly when its request's work commits. A
repeat with the same key and body gets that response back unchanged; a request that dies
before committing leaves nothing behind, so its retry simply runs.

Two copies of one request racing each other both run; the second to commit finds the key
taken (the primary key refuses it), rolls its work back and answers with the first's
response. The key costs no write transaction of its own."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.campaigns import Finish
from service.db import Database
from service.errors import Problem
from service.models import IdempotencyRecord

# Rejections that a repeat of the same request would meet again, so it is answered alike.
REMEMBERED = (403, 404, 409, 422)


def fingerprint(method: str, path: str, body: str) -> str:
    return hashlib.sha256(f"{method} {path}\n{body}".encode()).hexdigest()


class _KeyTaken(Exception):
    """A copy of this request committed first; this one's transaction must roll back."""


def _stored(db: Database, scope: str, key: str, print_: str) -> tuple[int, Any] | None:
    """(status, body) of the response stored under the key, None when it is free."""
    with db.read() as session:
        record = session.get(IdempotencyRecord, (scope, key))
    if record is None:
        return None
    if record.fingerprint != print_:
        raise Problem(
            422,
            "idempotency-key-reused",
            "Idempotency-Key: this key was used with a different request",
            field="Idempotency-Key",
        )
    return record.response_status, record.response_body


def _take(session: Session, scope: str, key: str, print_: str, status: int, body: Any) -> None:
    session.flush()  # the request's own rows first: their errors are not the key's
    session.add(
        IdempotencyRecord(
            scope=scope, key=key, fingerprint=print_, response_status=status, response_body=body
        )
    )
    try:
        session.flush()
    except IntegrityError:
        raise _KeyTaken from None


def run(
    db: Database,
    scope: str,
    key: str | None,
    print_: str,
    action: Callable[[Finish | None], dict[str, Any]],
    status: int,
) -> tuple[int, Any]:
    """Run ``action`` so that its work commits at most once per (scope, key); returns
    (status, body) of the response every request with this key gets."""
    if key is None:
        return status, action(None)
    if not 1 <= len(key) <= 255:
        raise Problem(
            422,
            "invalid-idempotency-key",
            "Idempotency-Key: must be 1 to 255 characters",
            field="Idempotency-Key",
        )
    stored = _stored(db, scope, key, print_)
    if stored is not None:
        return stored

    def finish(session: Session, code: int, body: dict[str, Any]) -> None:
        _take(session, scope, key, print_, code, body)

    try:
        return status, action(finish)
    except _KeyTaken:
        pass
    except Problem as problem:
        if problem.status not in REMEMBERED or _remember(db, scope, key, print_, problem):
            raise
    stored = _stored(db, scope, key, print_)
    assert stored is not None, "a key is only taken by a committed response"
    return stored


def _remember(db: Database, scope: str, key: str, print_: str, problem: Problem) -> bool:
    """Store a rejection as the key's response; False when a copy of the request committed
    first (its success may be what caused this rejection)."""
    try:
        with db.write() as session:
            _take(session, scope, key, print_, problem.status, problem.body())
    except _KeyTaken:
        return False
    return True
