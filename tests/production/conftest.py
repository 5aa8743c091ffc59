"""Production-readiness fixtures. In-process apps reuse the service suite's fixtures (an app on
SQLite and, in CI, PostgreSQL, driven through Starlette's TestClient); real processes reuse the
integration suite's ``ServerProcess``: one ``basil serve`` per database for the whole session
(the fault tests kill and restart it; the next test finds it running again)."""

from __future__ import annotations

import contextlib

import pytest

from benchmarks.server_process import ServerProcess, scratch_postgres_database
from tests.conftest import DATABASES, POSTGRES_URL
from tests.service.conftest import ADMIN, ADMIN_KEY, client, db, settings  # noqa: F401

__all__ = ["ADMIN", "ADMIN_KEY"]
UNIT_BOX = {
    "parameters": [
        {"name": "x0", "type": "continuous", "low": 0.0, "high": 1.0},
        {"name": "x1", "type": "continuous", "low": 0.0, "high": 1.0},
    ]
}


@pytest.fixture(scope="session", params=DATABASES)
def live_server(request, tmp_path_factory):
    """A real server on each database (PostgreSQL only when BASIL_TEST_POSTGRES_URL is set),
    without a ``basil worker``: the tests that need one start and kill their own. No shared
    JAX compilation cache: the worker-kill test needs a worker that compiles from cold."""
    with contextlib.ExitStack() as stack:
        url = None
        if request.param == "postgresql":
            if not POSTGRES_URL:
                pytest.skip("PostgreSQL only: set BASIL_TEST_POSTGRES_URL")
            url = stack.enter_context(scratch_postgres_database(POSTGRES_URL))
        directory = tmp_path_factory.mktemp(request.param)
        yield stack.enter_context(ServerProcess(directory, url))


# A test that only means something on PostgreSQL (procrastinate workers, a restart of the
# database server, the soak) gets only the PostgreSQL instance of ``live_server``.
postgres_only = pytest.mark.parametrize("live_server", ["postgresql"], indirect=True)
sqlite_only = pytest.mark.parametrize("live_server", ["sqlite"], indirect=True)


@pytest.fixture
def server(live_server):
    if not live_server.running:
        live_server.start()
    return live_server
