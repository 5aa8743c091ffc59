"""The Docker entrypoint, run directly (no Docker engine here): migrate, start the API,
``/readyz``, stop, on SQLite and PostgreSQL; on PostgreSQL the worker it starts runs a job.
And the image and compose files say what the deployment needs."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import yaml
from sqlalchemy import create_engine, inspect

from benchmarks.server_process import free_port, scratch_postgres_database
from tests.conftest import DATABASES, POSTGRES_URL
from tests.service.conftest import campaign_body

pytestmark = pytest.mark.integration

DOCKER = Path(__file__).resolve().parents[2] / "docker"
ENTRYPOINT = DOCKER / "entrypoint.sh"
ADMIN_KEY = "docker-admin-key"


@pytest.fixture(params=DATABASES)
def database_env(request, tmp_path):
    env = {
        **os.environ,
        "BASIL_DATA_DIR": str(tmp_path),
        "BASIL_ADMIN_KEY": ADMIN_KEY,
        "BASIL_HOST": "127.0.0.1",
        "BASIL_PORT": str(free_port()),
        "BASIL_DB_WAIT_S": "10",
        "BASIL_BIN": str(Path(sys.executable).with_name("basil")),
        "JAX_PLATFORMS": "cpu",
    }
    env.pop("BASIL_DATABASE_URL", None)
    with contextlib.ExitStack() as stack:
        if request.param == "postgresql":
            env["BASIL_DATABASE_URL"] = stack.enter_context(scratch_postgres_database(POSTGRES_URL))
        yield env


def entrypoint(env, *args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [str(ENTRYPOINT), *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kwargs,
    )


def stop(process: subprocess.Popen) -> str:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)  # reaches the server itself: the script exec'd it
    output, _ = process.communicate(timeout=60)
    return output


def test_prod_entrypoint_migrates_serves_and_stops(database_env):
    env = database_env
    migrate = subprocess.run(
        [str(ENTRYPOINT), "migrate"], env=env, capture_output=True, text=True, timeout=300
    )
    assert migrate.returncode == 0, migrate.stdout + migrate.stderr
    url = env.get("BASIL_DATABASE_URL") or f"sqlite:///{env['BASIL_DATA_DIR']}/basil.db"
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url.split("://", 1)[1]
    engine = create_engine(url)
    try:
        tables = set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
    assert {"campaigns", "experiments", "observations", "jobs", "alembic_version"} <= tables

    api = entrypoint(env, "api")
    workers = [entrypoint(env, "worker")] if "BASIL_DATABASE_URL" in env else []
    base = f"http://127.0.0.1:{env['BASIL_PORT']}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert api.poll() is None, api.communicate()[0]
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            assert time.monotonic() < deadline, "the API did not get ready"
            time.sleep(0.2)
        headers = {"Authorization": f"Bearer {ADMIN_KEY}"}
        with httpx.Client(base_url=base, headers=headers, timeout=60) as http:
            cid = http.post("/v1/campaigns", json=campaign_body()).json()["id"]
            job = http.post(f"/v1/campaigns/{cid}/proposals", json={"count": 2, "async": True})
            assert job.status_code == 202
            deadline = time.monotonic() + 120
            while (state := http.get(f"/v1/jobs/{job.json()['id']}").json())["status"] in (
                "queued",
                "running",
            ):
                assert time.monotonic() < deadline, state
                time.sleep(0.2)
            assert state["status"] == "succeeded" and len(state["result"]["experiments"]) == 2
    finally:
        outputs = [stop(process) for process in (*workers, api)]
    # uvicorn shuts down gracefully on SIGTERM and then re-raises it, hence -SIGTERM.
    assert api.returncode in (0, -signal.SIGTERM), outputs[-1]
    assert "entrypoint: database migrated" in outputs[-1]
    assert "Application shutdown complete" in outputs[-1]
    for worker, output in zip(workers, outputs, strict=False):
        assert worker.returncode in (0, -signal.SIGTERM), output


def test_prod_entrypoint_refuses_an_unknown_command(tmp_path):
    result = subprocess.run(
        [str(ENTRYPOINT), "frobnicate"],
        capture_output=True,
        text=True,
        env={**os.environ, "BASIL_DATA_DIR": str(tmp_path)},
    )
    assert result.returncode == 2 and "usage" in result.stderr


def test_prod_entrypoint_gives_up_on_an_unreachable_database(tmp_path):
    env = {
        **os.environ,
        "BASIL_DB_WAIT_S": "0",  # one attempt
        "BASIL_DATABASE_URL": f"postgresql://nobody@127.0.0.1:{free_port()}/none",
        "BASIL_BIN": str(Path(sys.executable).with_name("basil")),
    }
    result = subprocess.run(
        [str(ENTRYPOINT), "migrate"], capture_output=True, text=True, env=env, timeout=120
    )
    assert result.returncode == 1 and "did not accept the migration" in result.stderr


def test_prod_compose_and_dockerfile_share_the_entrypoint():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"api", "worker", "db"}
    assert services["api"]["command"] == ["api"] and services["worker"]["command"] == ["worker"]
    assert all("healthcheck" in service for service in services.values())
    assert "pgdata:/var/lib/postgresql/data" in services["db"]["volumes"]
    assert "pgdata" in compose["volumes"]
    for name in ("api", "worker"):
        assert services[name]["environment"]["BASIL_DATABASE_URL"].startswith("postgresql://")
        assert services[name]["depends_on"]["db"]["condition"] == "service_healthy"
    dockerfile = (DOCKER / "Dockerfile").read_text()
    assert "COPY docker/entrypoint.sh /usr/local/bin/basil-entrypoint" in dockerfile
    assert 'ENTRYPOINT ["basil-entrypoint"]' in dockerfile and "HEALTHCHECK" in dockerfile
    assert "USER basil" in dockerfile  # not root
