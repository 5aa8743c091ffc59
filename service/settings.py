"""Every setting of the service in one place (environment variables prefixed ``BASIL_``)."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1024 * 1024


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BASIL_", env_file=".env", extra="ignore")

    data_dir: Path = Path(".basil")
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default: SQLite file under data_dir"
    )
    admin_key: SecretStr | None = Field(
        default=None, description="admin bearer key; generated at first start when unset"
    )
    host: str = "127.0.0.1"
    port: int = 8000
    max_body_bytes: int = 8 * MiB
    cors_origins: list[str] = Field(default_factory=list, description="empty: CORS off")
    auth_failure_burst: int = Field(20, description="failed authentications tolerated at once")
    auth_failure_refill_per_s: float = Field(0.2, description="tokens regained per second")
    auth_cache_s: float = Field(60.0, description="how long a verified key skips argon2")
    job_backend: str = Field(
        "auto", description="auto | inprocess | procrastinate (auto: by database)"
    )
    job_poll_s: float = 1.0
    compilation_cache_dir: Path | None = Field(
        default=None, description="persistent JAX compilation cache; default: data_dir/jax-cache"
    )
    merge_proposals: bool = Field(
        False,
        description="serve concurrent same-shape proposals with one vmapped planner call "
        "(off by default: on CPU it did not pay, see benchmarks/service_load.py)",
    )
    warm_up: bool = Field(True, description="compile the hosted agents' planners at start")
    worker_healthcheck_s: int = Field(
        60,
        ge=1,
        description="with several HTTP workers (``basil serve --workers N``): how long a worker "
        "may leave uvicorn's health check unanswered before it is killed and replaced; "
        "uvicorn's 5 s killed workers still compiling their planners on a busy machine, and "
        "each replacement compiled again",
    )
    request_threads: int = Field(
        4,
        ge=1,
        description="threads running the routes' blocking work at once (anyio's default: 40); "
        "the rest queue: fewer runnable threads spend less on passing the GIL around, "
        "see benchmarks/service_load.py",
    )
    log_level: str = "info"

    @field_validator("database_url")
    @classmethod
    def _psycopg3(cls, url: str | None) -> str | None:
        """Plain ``postgresql://`` URLs mean psycopg 3 here, not SQLAlchemy's psycopg2."""
        if url and url.startswith(("postgres://", "postgresql://")):
            return "postgresql+psycopg://" + url.split("://", 1)[1]
        return url

    @cached_property
    def url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'basil.db'}"

    @property
    def jax_cache_dir(self) -> Path:
        return self.compilation_cache_dir or self.data_dir / "jax-cache"

    @property
    def is_sqlite(self) -> bool:
        return self.url.startswith("sqlite")

    @property
    def uses_procrastinate(self) -> bool:
        if self.job_backend == "auto":
            return not self.is_sqlite
        return self.job_backend == "procrastinate"
