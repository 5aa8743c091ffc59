"""Service fixtures: an app on the parametrised database (SQLite and, in CI, PostgreSQL),
driven in process through Starlette's TestClient."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.db import Database
from service.settings import Settings

ADMIN_KEY = "test-admin-key"
ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}


def space(pool: int | None = None) -> dict:
    parameters = [
        {"name": "temperature", "type": "continuous", "low": 280.0, "high": 400.0},
        {"name": "cycles", "type": "integer", "low": 1, "high": 10},
        {"name": "solvent", "type": "categorical", "choices": ["water", "ethanol", "dmso"]},
    ]
    if pool is None:
        return {"parameters": parameters}
    candidates = [
        {
            "temperature": 280.0 + (i * 0.01) % 120,
            "cycles": 1 + i % 10,
            "solvent": ["water", "ethanol"][i % 2],
        }
        for i in range(pool)
    ]
    return {"parameters": parameters, "candidates": candidates}


def campaign_body(**overrides) -> dict:
    body = {
        "name": "yield",
        "agent": "random",
        "design_space": space(),
        "objective": {"name": "yield", "goal": "maximize"},
        "budget": 20,
        "seed": 7,
    }
    return body | overrides


@pytest.fixture
def settings(database_url, tmp_path) -> Settings:
    return Settings(
        database_url=database_url,
        data_dir=tmp_path,
        admin_key=ADMIN_KEY,
        job_poll_s=0.05,
        job_backend="inprocess",
        auth_failure_burst=5,
    )


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings)) as test_client:
        yield test_client


@pytest.fixture
def db(client) -> Database:
    return client.app.state.runtime.db


def make_key(client, project: str, scopes: list[str]) -> dict[str, str]:
    response = client.post(
        "/v1/api-keys",
        headers=ADMIN,
        json={"name": f"{project}-key", "project": project, "scopes": scopes},
    )
    assert response.status_code == 201, response.text
    return {"Authorization": f"Bearer {response.json()['key']}"}


def make_campaign(client, headers=ADMIN, **overrides) -> dict:
    response = client.post("/v1/campaigns", headers=headers, json=campaign_body(**overrides))
    assert response.status_code == 201, response.text
    return response.json()


def propose(client, campaign_id: str, count: int, headers=ADMIN) -> list[dict]:
    response = client.post(
        f"/v1/campaigns/{campaign_id}/proposals", headers=headers, json={"count": count}
    )
    assert response.status_code == 201, response.text
    return response.json()["experiments"]
