"""Opaque list cursors: base64url of a small JSON array holding the sort key of the last
row returned. Lists are keyset-paginated, so a cursor stays valid while rows are added."""

from __future__ import annotations

import base64
import json
from typing import Any

from service.errors import Problem


def encode_cursor(*key: Any) -> str:
    raw = json.dumps(list(key), separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str | None, arity: int) -> list[Any] | None:
    if cursor is None:
        return None
    try:
        key = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
    except ValueError:
        key = None
    if not isinstance(key, list) or len(key) != arity:
        raise Problem(
            422, "invalid-cursor", "cursor: not a cursor this list returned", field="cursor"
        )
    return key
