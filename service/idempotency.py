"""``Idempotency-Key``: the first response to a request is stored with the write it made,
in the same transaction, so a key is taken exactly when its request's work commits. A
repeat with the same key and body gets that response back unchanged; a request that dies
before committing leaves nothing behind, so its retry simply runs.

The key is looked up inside the request's own first transaction (``Claim.check``), so it
costs no transaction of its own either. Two copies of one request racing each other may
both run; the second to commit finds the key taken (the primary key refuses it), rolls its
work back and answers with the first's response."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

from sqlalchemy import insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.db import Database
from service.errors import Problem
from service.models import IdempotencyRecord, utcnow

# Rejections that a repeat of the same request would meet again, so it is answered alike.
REMEMBERED = (403, 404, 409, 422)


def fingerprint(method: str, path: str, body: str) -> str:
    return hashlib.sha256(f"{method} {path}\n{body}".encode()).hexdigest()


class _KeyTaken(Exception):
    """A copy of this request committed first; this one's transaction must roll back."""


class _Answered(Exception):
    """The key already has a response: the request must do nothing and return it."""

    def __init__(self, record: IdempotencyRecord):
        # Read out now: the transaction's rollback expires the record.
        self.fingerprint = record.fingerprint
        self.answer = record.response_status, record.response_body


class Claim:
    """One request's key, used inside the request's own transactions."""

    def __init__(self, scope: str, key: str, print_: str):
        self.scope, self.key, self.print_ = scope, key, print_

    def check(self, session: Session) -> None:
        """In the request's first transaction, before any work: a key already answered
        ends the request there with that answer."""
        record = session.get(IdempotencyRecord, (self.scope, self.key))
        if record is not None:
            raise _Answered(record)

    def take(self, session: Session, status: int, body: Any) -> None:
        """In the transaction of the request's writes, with the response it returns."""
        session.flush()  # the request's own rows first: their errors are not the key's
        record = {
            "scope": self.scope,
            "key": self.key,
            "fingerprint": self.print_,
            "response_status": status,
            "response_body": body,
            "created_at": utcnow(),
        }
        try:
            session.execute(_INSERT_RECORD, record)
        except IntegrityError:
            raise _KeyTaken from None


_INSERT_RECORD = insert(IdempotencyRecord.__table__)  # Core: no unit of work for one row


def _answer(answered: _Answered, print_: str) -> tuple[int, Any]:
    if answered.fingerprint != print_:
        raise Problem(
            422,
            "idempotency-key-reused",
            "Idempotency-Key: this key was used with a different request",
            field="Idempotency-Key",
        )
    return answered.answer


def run(
    db: Database,
    scope: str,
    key: str | None,
    print_: str,
    action: Callable[[Claim | None], dict[str, Any]],
    status: int,
) -> tuple[int, Any]:
    """Run ``action`` so that its work commits at most once per (scope, key); returns
    (status, body) of the response every request with this key gets. ``action`` calls
    ``check`` and ``take`` of the claim it is given (``None`` when there is no key)."""
    if key is None:
        return status, action(None)
    if not 1 <= len(key) <= 255:
        raise Problem(
            422,
            "invalid-idempotency-key",
            "Idempotency-Key: must be 1 to 255 characters",
            field="Idempotency-Key",
        )
    claim = Claim(scope, key, print_)
    try:
        return status, action(claim)
    except _Answered as answered:
        return _answer(answered, print_)
    except _KeyTaken:
        pass
    except Problem as problem:
        if problem.status not in REMEMBERED or _remember(db, claim, problem):
            raise
    # A copy committed first, so its response is the key's.
    try:
        with db.read() as session:
            claim.check(session)
    except _Answered as answered:
        return _answer(answered, print_)
    raise AssertionError("a key is only taken by a committed response")


def _remember(db: Database, claim: Claim, problem: Problem) -> bool:
    """Store a rejection as the key's response; False when a copy of the request committed
    first (its success may be what caused this rejection)."""
    try:
        with db.write() as session:
            claim.take(session, problem.status, problem.body())
    except _KeyTaken:
        return False
    return True
