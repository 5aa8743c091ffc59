"""API keys: ``basil_<id>_<secret>``. The public ``id`` finds the row, the secret is only
stored as an argon2 hash and checked by argon2's constant-time verify. A verified key is
remembered for a short while (by its SHA-256) so that argon2 does not run per request.
Failed authentications are rate-limited per client address."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db import Database
from service.models import ApiKey, Project

SCOPES = ("read", "propose", "observe", "admin")
DEFAULT_PROJECT = "default"
ENV_ADMIN_ID = "env-admin"
# OWASP's minimum argon2id setting: the secrets are 256 random bits, so the hash guards a
# leaked table without needing to be slow, and a verify costs little CPU per new client.
_hasher = PasswordHasher(time_cost=2, memory_cost=19_456, parallelism=1)
_DUMMY_HASH = _hasher.hash("basil-dummy-secret")


@dataclass(frozen=True)
class Principal:
    key_id: str
    name: str
    project_id: str
    project: str
    scopes: frozenset[str]

    @property
    def is_admin(self) -> bool:
        return "admin" in self.scopes

    def allows(self, scope: str) -> bool:
        return self.is_admin or scope in self.scopes


def new_key() -> tuple[str, str, str]:
    """(key id, full bearer key, argon2 hash of the secret)."""
    key_id = secrets.token_hex(8)
    secret = secrets.token_urlsafe(32)
    return key_id, f"basil_{key_id}_{secret}", _hasher.hash(secret)


def get_or_create_project(session: Session, name: str) -> Project:
    project = session.scalars(select(Project).where(Project.name == name)).one_or_none()
    if project is None:
        project = Project(name=name)
        session.add(project)
        session.flush()
    return project


def create_key(session: Session, name: str, project: str, scopes: list[str]) -> tuple[ApiKey, str]:
    """Store a new key; returns the row and the bearer key (the only time it is seen)."""
    key_id, key, secret_hash = new_key()
    row = ApiKey(
        id=key_id,
        name=name,
        project_id=get_or_create_project(session, project).id,
        scopes=sorted(set(scopes)),
        secret_hash=secret_hash,
    )
    session.add(row)
    session.flush()
    return row, key


def ensure_admin_key(session: Session, configured: str | None) -> str | None:
    """The bearer key to print once at first start: a fresh admin key when none is
    configured (``BASIL_ADMIN_KEY``) and none was generated before; else ``None``."""
    get_or_create_project(session, DEFAULT_PROJECT)
    if configured:
        return None
    rows = session.scalars(select(ApiKey).where(ApiKey.revoked_at.is_(None))).all()
    if any("admin" in row.scopes for row in rows):
        return None
    _, key = create_key(session, "admin", DEFAULT_PROJECT, ["admin"])
    return key


class Authenticator:
    def __init__(self, admin_key: str | None, cache_s: float):
        self._admin_key = admin_key
        self._cache_s = cache_s
        self._cache: dict[bytes, tuple[float, Principal]] = {}
        self._lock = threading.Lock()

    def authenticate(self, db: Database, token: str) -> Principal | None:
        """The key's principal; a verified key (the admin key too) is remembered for
        ``cache_s``, so a busy robot's requests skip argon2 and the database."""
        remembered = self.remembered(token)
        if remembered is not None:
            return remembered
        digest, now = hashlib.sha256(token.encode()).digest(), time.monotonic()
        with db.read() as session:
            principal = self._verify(session, token)
        if principal is not None:
            with self._lock:
                self._cache[digest] = (now + self._cache_s, principal)
        return principal

    def remembered(self, token: str) -> Principal | None:
        """The principal of a key verified less than ``cache_s`` ago; no I/O."""
        digest = hashlib.sha256(token.encode()).digest()
        with self._lock:
            cached = self._cache.get(digest)
        return cached[1] if cached and cached[0] > time.monotonic() else None

    def _verify(self, session: Session, token: str) -> Principal | None:
        if self._admin_key and hmac.compare_digest(token.encode(), self._admin_key.encode()):
            project = session.scalars(
                select(Project).where(Project.name == DEFAULT_PROJECT)
            ).one()  # created at start by ensure_admin_key
            return Principal(ENV_ADMIN_ID, "admin", project.id, project.name, frozenset({"admin"}))
        parts = token.split("_", 2)  # the secret may itself contain "_"
        well_formed = len(parts) == 3 and parts[0] == "basil"
        key_id, secret = (parts[1], parts[2]) if well_formed else ("", "")
        row = session.get(ApiKey, key_id) if key_id else None
        try:
            # Verify against a dummy hash when the id is unknown: same work either way.
            _hasher.verify(row.secret_hash if row else _DUMMY_HASH, secret or token)
        except (VerificationError, InvalidHashError):
            return None
        if row is None or row.revoked_at is not None:
            return None
        project = session.get(Project, row.project_id)
        return Principal(row.id, row.name, project.id, project.name, frozenset(row.scopes))


class FailureLimiter:
    """A token bucket per client address that only failed authentications drain."""

    MAX_ADDRESSES = 100_000

    def __init__(self, burst: int, refill_per_s: float):
        self._burst = burst
        self._refill = refill_per_s
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def _level(self, address: str, now: float) -> float:
        tokens, stamp = self._buckets.get(address, (float(self._burst), now))
        return min(float(self._burst), tokens + (now - stamp) * self._refill)

    def retry_after(self, address: str) -> int | None:
        """Seconds to wait when ``address`` has no tokens left, else ``None``."""
        now = time.monotonic()
        with self._lock:
            level = self._level(address, now)
        if level >= 1.0:
            return None
        return max(1, int((1.0 - level) / self._refill + 0.999))

    def fail(self, address: str) -> None:
        now = time.monotonic()
        with self._lock:
            if len(self._buckets) >= self.MAX_ADDRESSES:  # forget addresses that refilled
                self._buckets = {
                    a: b for a, b in self._buckets.items() if self._level(a, now) < self._burst
                }
            self._buckets[address] = (max(0.0, self._level(address, now) - 1.0), now)
