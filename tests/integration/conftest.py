"""Real ``basil serve`` processes driven over loopback HTTP with ``service.client``.

One server per database (SQLite, and PostgreSQL when ``BASIL_TEST_POSTGRES_URL`` is set, as
in CI) serves the whole session: starting one costs seconds, more than most tests. Tests stay
independent through projects: each gets a fresh project and an API key of it, so it sees
only its own campaigns. A test may kill or restart the server; the next one finds it running.
"""

from __future__ import annotations

import contextlib
import os
import uuid

import pytest

from agents.registry import agent_ids
from benchmarks.server_process import ServerProcess, scratch_postgres_database
from service.client import BasilClient

POSTGRES_URL = os.environ.get("BASIL_TEST_POSTGRES_URL")
DATABASES = ["sqlite"] + (["postgresql"] if POSTGRES_URL else [])

# The hosted agents the campaign tests run, where this checkout has them.
CAMPAIGN_AGENTS = [agent for agent in ("random", "gp-ei") if agent in agent_ids()]

BOX = {
    "parameters": [
        {"name": "temperature", "type": "continuous", "low": 20.0, "high": 80.0},
        {"name": "ratio", "type": "continuous", "low": 0.01, "high": 1.0, "log_scale": True},
    ]
}


def pytest_generate_tests(metafunc):
    """A test taking ``agent`` runs once per hosted agent of ``CAMPAIGN_AGENTS``."""
    if "agent" in metafunc.fixturenames:
        metafunc.parametrize("agent", CAMPAIGN_AGENTS)


@pytest.fixture(scope="session")
def jax_cache(tmp_path_factory):
    """One persistent JAX compilation cache for every server of the session: a restarted
    server, or the one on the second database, does not compile the planners again."""
    return {"JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax-cache")),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}


@pytest.fixture(scope="session", params=DATABASES)
def live_server(request, tmp_path_factory, jax_cache):
    """The session's server on one database; on PostgreSQL with a ``basil worker`` for jobs."""
    with contextlib.ExitStack() as stack:
        url = None
        if request.param == "postgresql":
            url = stack.enter_context(scratch_postgres_database(POSTGRES_URL))
        process = stack.enter_context(
            ServerProcess(tmp_path_factory.mktemp(request.param), url, env=jax_cache))
        if url is not None:
            process.start_worker()
        yield process


@pytest.fixture
def server(live_server):
    """The running server: ``base_url``, ``admin_key``, ``restart(kill=...)``, ``kill()``."""
    if not live_server.running:
        live_server.start()
    return live_server


@pytest.fixture
def admin(server):
    with BasilClient(server.base_url, server.admin_key) as client:
        yield client


@pytest.fixture
def project():
    return f"test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def project_key(admin, project):
    """A key of this test's own project with the read, propose and observe scopes."""
    return admin.create_api_key("robot", project, ["read", "propose", "observe"])["key"]


@pytest.fixture
def client(server, project_key):
    with BasilClient(server.base_url, project_key) as robot:
        yield robot


@pytest.fixture
def model_agent():
    """The GP agent where present (a belief with real content), else ``random``."""
    return CAMPAIGN_AGENTS[-1]


@pytest.fixture
def box():
    """A two-parameter box: one linear, one log-scale continuous parameter."""
    return BOX


@pytest.fixture
def new_campaign(client):
    """``new_campaign(agent="random", client=..., **fields)``: a campaign on ``box``."""

    def create(agent: str = "random", client: BasilClient = client, **fields):
        body = {"name": f"{agent} campaign", "agent": agent, "design_space": BOX,
                "objective": {"name": "yield", "goal": "maximize"}, "budget": 20, "seed": 7,
                **fields}
        return client.create_campaign(**body)

    return create
