"""Engines, sessions and the one way to write: a transaction that serialises writers of a
campaign in the database (``BEGIN IMMEDIATE`` on SQLite, ``SELECT ... FOR UPDATE`` on
PostgreSQL) and bumps its version."""

from __future__ import annotations

import collections
import contextlib
import functools
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Engine, Update, bindparam, create_engine, event, text, update
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

import migrations
from service.models import Campaign, utcnow

MIGRATIONS_DIR = Path(next(iter(migrations.__path__))).resolve()  # works for editable installs too
_IMMEDIATE = "basil_sqlite_immediate"


def make_engine(url: str) -> Engine:
    if not url.startswith("sqlite"):
        return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)
    database = make_url(url).database
    if database and database != ":memory:":
        Path(database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

    @event.listens_for(engine, "connect")
    def _configure(dbapi_connection, _record) -> None:
        # Let SQLAlchemy, not the sqlite3 module, issue BEGIN (so it can be IMMEDIATE).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(conn) -> None:
        immediate = conn.get_execution_options().get(_IMMEDIATE, False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


_HANDED_OVER = -1  # owner between a release and the next waiter's wake-up (no thread has it)


class FifoLock:
    """A reentrant lock that its waiters get in the order they asked for it."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._waiters: collections.deque[threading.Lock] = collections.deque()
        self._owner: int | None = None
        self._depth = 0

    def __enter__(self) -> None:
        me = threading.get_ident()
        with self._guard:
            if self._owner == me:
                self._depth += 1
                return
            if self._owner is None:
                self._owner, self._depth = me, 1
                return
            turn = threading.Lock()
            turn.acquire()
            self._waiters.append(turn)
        turn.acquire()  # the holder releases it when handing the lock over to us
        self._owner, self._depth = me, 1

    def __exit__(self, *exc_info: object) -> None:
        with self._guard:
            self._depth -= 1
            if self._depth:
                return
            if self._waiters:
                self._owner = _HANDED_OVER
                self._waiters.popleft().release()
            else:
                self._owner = None


@dataclass
class Database:
    """Two session factories over one pool: plain reads, and writes that take the lock."""

    engine: Engine

    def __post_init__(self) -> None:
        self.is_sqlite = self.engine.dialect.name == "sqlite"
        # SQLite has one writer at a time and makes the others poll with growing sleeps (up
        # to 100 ms each), so under load some writers starved for seconds; queueing this
        # process's writers on a lock first leaves SQLite's wait to other processes. The
        # queue is first come, first served: with 32 writers on an RLock, whoever was
        # running took it again ahead of older waiters, and the p99 of a proposal paid.
        self._write_lock = FifoLock() if self.is_sqlite else contextlib.nullcontext()
        writer = self.engine.execution_options(**{_IMMEDIATE: True}) if self.is_sqlite else None
        self._reads = sessionmaker(self.engine, expire_on_commit=False)
        self._writes = sessionmaker(writer or self.engine, expire_on_commit=False)

    @classmethod
    def from_url(cls, url: str) -> Database:
        return cls(make_engine(url))

    @contextlib.contextmanager
    def read(self) -> Iterator[Session]:
        with self._reads() as session, session.begin():
            yield session

    @contextlib.contextmanager
    def write(self) -> Iterator[Session]:
        """One transaction; on SQLite it holds the database write lock from its start."""
        with self._write_lock, self._writes() as session, session.begin():
            yield session

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        self.engine.dispose()


def bump(campaign: Campaign) -> int:
    campaign.version += 1
    campaign.updated_at = utcnow()
    return campaign.version


@functools.cache
def _bump_statement(by_version: bool, by_project: bool) -> Update:
    """Built once per shape: constructing the expression cost more than running it."""
    campaigns = Campaign.__table__.c
    conditions = [campaigns.id == bindparam("campaign"), campaigns.archived.is_(False)]
    if by_version:
        conditions.append(campaigns.version == bindparam("seen_version"))
    if by_project:
        conditions.append(campaigns.project_id == bindparam("project"))
    return (
        update(Campaign.__table__)
        .where(*conditions)
        .values(
            version=campaigns.version + 1,
            updated_at=bindparam("bumped_at", type_=campaigns.updated_at.type),
        )
        .returning(campaigns.version)
    )


def bump_where(
    session: Session,
    campaign_id: str,
    *,
    version: int | None = None,
    project_id: str | None = None,
) -> int | None:
    """Lock, check and bump an unarchived campaign in one statement: its new version, or
    None when no row has this ``version`` (if given) in this project (if given); the
    caller then looks at the row to say why."""
    statement = _bump_statement(version is not None, project_id is not None)
    parameters = {"campaign": campaign_id, "seen_version": version, "project": project_id}
    return session.scalar(statement, {"bumped_at": utcnow(), **parameters})


def include_object(obj, name, type_, reflected, compare_to) -> bool:
    """Alembic filter: procrastinate's tables are its own, not our models'."""
    return not (type_ == "table" and name.startswith("procrastinate_"))


def alembic_config(url: str):
    from alembic.config import Config

    config = Config(str(MIGRATIONS_DIR / "alembic.ini"))
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade(url: str, revision: str = "head") -> None:
    """Migrate to ``revision``; safe when several processes start at once (the migration
    runs inside one locked transaction)."""
    from alembic import command

    engine = make_engine(url)
    try:
        options = {_IMMEDIATE: True} if engine.dialect.name == "sqlite" else {}
        with engine.execution_options(**options).begin() as conn:
            if engine.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(4242424242)"))
            config = alembic_config(url)
            config.attributes["connection"] = conn
            command.upgrade(config, revision)
    finally:
        engine.dispose()
