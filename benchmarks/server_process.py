"""A real ``basil serve`` process on a free loopback port, for the integration tests and the
service benchmark: start, wait for ``/readyz``, restart (gracefully or after SIGKILL), stop."""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx


@contextlib.contextmanager
def scratch_postgres_database(server_url: str) -> Iterator[str]:
    """A fresh, empty database on the PostgreSQL server of ``server_url``; dropped after."""
    import psycopg
    from sqlalchemy.engine import make_url

    base = make_url(server_url)
    name = f"basil_bench_{uuid.uuid4().hex[:12]}"
    admin_dsn = base.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(admin_dsn, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield base.set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(admin_dsn, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """One ``basil serve`` child process (and any ``basil worker``s). ``database_url=None``
    (or a SQLite URL) uses the embedded default: SQLite under ``data_dir``. The port and the
    admin key survive restarts; ``stop``, ``kill`` and ``restart`` act on the API process.
    ``api_workers > 1`` runs ``basil serve --workers N`` (PostgreSQL only)."""

    def __init__(
        self,
        data_dir: Path,
        database_url: str | None = None,
        *,
        env: dict[str, str] | None = None,
        ready_timeout: float = 120.0,
        api_workers: int = 1,
    ):
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.database_url = None if database_url and database_url.startswith("sqlite") else (
            database_url)
        self.port = free_port()
        self.admin_key = "basil-admin-" + secrets.token_hex(16)
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.log_path = self.data_dir / "server.log"
        self.ready_timeout = ready_timeout
        self._extra_env = env or {}
        self.api_workers = api_workers
        self.process: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def backend(self) -> str:
        return "sqlite" if self.database_url is None else "postgresql"

    def _env(self) -> dict[str, str]:
        env = {
            **os.environ,
            "BASIL_DATA_DIR": str(self.data_dir),
            "BASIL_HOST": "127.0.0.1",
            "BASIL_PORT": str(self.port),
            "BASIL_ADMIN_KEY": self.admin_key,
            "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
            **self._extra_env,
        }
        env.pop("BASIL_DATABASE_URL", None)
        if self.database_url is not None:
            env["BASIL_DATABASE_URL"] = self.database_url
        return env

    def _spawn(self, command: str, log_path: Path, *args: str) -> subprocess.Popen:
        # Its own process group, so that ``kill`` and ``close`` reach the processes it
        # spawns too: an API worker of ``--workers 2`` outlived a stopped supervisor once.
        with log_path.open("ab") as log:
            return subprocess.Popen(
                [sys.executable, "-m", "service.cli", command, *args],
                env=self._env(), stdout=log, stderr=subprocess.STDOUT,
                cwd=Path(__file__).resolve().parent.parent, start_new_session=True,
            )

    def start(self) -> ServerProcess:
        if self.running:
            raise RuntimeError("server already running")
        workers = ("--workers", str(self.api_workers)) if self.api_workers > 1 else ()
        self.process = self._spawn("serve", self.log_path, *workers)
        self._wait_ready()
        return self

    def start_worker(self) -> subprocess.Popen:
        """A ``basil worker`` on the same database (PostgreSQL runs jobs only there);
        stopped with the server by ``close``."""
        worker = self._spawn("worker", self.data_dir / f"worker{len(self.workers)}.log")
        self.workers.append(worker)
        return worker

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"basil serve exited with {self.process.returncode}:\n"
                                   + self.log_tail())
            try:
                if httpx.get(f"{self.base_url}/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.kill()
        raise TimeoutError(f"basil serve not ready after {self.ready_timeout} s:\n"
                           + self.log_tail())

    def metric_totals(self) -> dict[str, float]:
        """The server's ``/metrics``, summed over labels per sample name."""
        from prometheus_client.parser import text_string_to_metric_families

        text = httpx.get(f"{self.base_url}/metrics", timeout=30.0).text
        totals: dict[str, float] = {}
        for family in text_string_to_metric_families(text):
            for sample in family.samples:
                totals[sample.name] = totals.get(sample.name, 0.0) + sample.value
        return totals

    def wait_for_warm_up(self, timeout_s: float = 900.0) -> float:
        """Seconds until the warm-up has compiled every hosted agent (measurements taken
        before would time the compiler)."""
        start = time.monotonic()
        while self.metric_totals().get("basil_warm_up_running", 0.0) > 0:
            if time.monotonic() - start > timeout_s:
                raise TimeoutError("the server's warm-up did not finish")
            time.sleep(0.5)
        return time.monotonic() - start

    def log_tail(self, lines: int = 40) -> str:
        if not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def stop(self, timeout: float = 15.0) -> None:
        """SIGTERM, then SIGKILL if it does not exit within ``timeout``; then SIGKILL to
        whatever it spawned and left behind."""
        if not self.running:
            return
        self.process.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout)
        self.kill()

    def kill(self) -> None:
        """SIGKILL to the server and every process it spawned: no chance to flush or clean up."""
        if self.process is not None:
            _kill_group(self.process)

    def restart(self, *, kill: bool = False) -> ServerProcess:
        self.kill() if kill else self.stop()
        return self.start()

    def close(self) -> None:
        """Stop the server and every worker."""
        self.stop()
        for worker in self.workers:
            worker.terminate()
        for worker in self.workers:
            with contextlib.suppress(subprocess.TimeoutExpired):
                worker.wait(15)
            _kill_group(worker)

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _kill_group(process: subprocess.Popen) -> None:
    """SIGKILL to the process group ``_spawn`` started ``process`` in (a no-op once every
    member has exited), then reap ``process``."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()
