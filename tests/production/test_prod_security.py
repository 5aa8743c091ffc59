"""Security, one test per item: hashed keys, constant-time checks, a rate limit on failed
authentications, the 8 MiB body limit (streamed), no secret in logs, CORS off by default."""

from __future__ import annotations

import json

import httpx
import pytest
from argon2 import PasswordHasher
from fastapi.testclient import TestClient
from sqlalchemy import select

from benchmarks.server_process import ServerProcess
from service import security
from service.app import create_app
from service.models import Base
from tests.service.conftest import ADMIN, ADMIN_KEY, campaign_body, make_key

MiB = 1024 * 1024


def every_stored_value(db) -> str:
    """Every row of every table of ours, as text."""
    with db.read() as session:
        return "\n".join(
            repr(tuple(row))
            for table in Base.metadata.sorted_tables
            for row in session.execute(select(table)).all()
        )


def test_prod_keys_are_stored_as_argon2id_hashes_only(client, db, settings):
    response = client.post(
        "/v1/api-keys", headers=ADMIN, json={"name": "robot", "project": "lab", "scopes": ["read"]}
    )
    assert response.status_code == 201
    key = response.json()["key"]
    key_id, secret = key.split("_", 2)[1:]
    bearer = {"Authorization": f"Bearer {key}"}
    assert client.get("/v1/campaigns", headers=bearer).status_code == 200
    stored = every_stored_value(db)
    assert secret not in stored and key not in stored and ADMIN_KEY not in stored
    from service.models import ApiKey

    with db.read() as session:
        row = session.get(ApiKey, key_id)
    assert row.secret_hash.startswith("$argon2id$")
    assert security._hasher.verify(row.secret_hash, secret)
    if settings.is_sqlite:  # nor in the raw file or its write-ahead log
        for path in settings.data_dir.glob("basil.db*"):
            assert secret.encode() not in path.read_bytes()


def test_prod_wrong_secrets_fail_and_cost_one_argon2_verify(client, monkeypatch):
    good = make_key(client, "lab", ["read"])["Authorization"].removeprefix("Bearer ")
    prefix, key_id, secret = good.split("_", 2)
    verifies = []

    class CountingHasher(PasswordHasher):
        def verify(self, hash_, password) -> bool:
            verifies.append(hash_)
            return super().verify(hash_, password)

    real = security._hasher
    monkeypatch.setattr(
        security, "_hasher", CountingHasher(real.time_cost, real.memory_cost, real.parallelism)
    )
    flipped = secret[:-1] + ("A" if secret[-1] != "A" else "B")
    attempts = [
        f"{prefix}_{key_id}_{flipped}",  # the right id, one character of the secret wrong
        f"{prefix}_{key_id}_{secret[:-1]}",  # a prefix of the right secret
        f"{prefix}_{'0' * len(key_id)}_{secret}",  # an unknown id with the right secret
        ADMIN_KEY[:-1] + "x",  # the admin key with its last character wrong
    ]
    for attempt in attempts:
        response = client.get("/v1/agents", headers={"Authorization": f"Bearer {attempt}"})
        assert response.status_code == 401, attempt
    # The known and the unknown id cost the same argon2 verify (the unknown against a dummy
    # hash), so response time does not tell which ids exist; the admin key is compared
    # with hmac.compare_digest before any lookup.
    assert len(verifies) == len(attempts)
    assert verifies[2] == security._DUMMY_HASH
    assert client.get("/v1/agents", headers={"Authorization": f"Bearer {good}"}).status_code == 200


def test_prod_failed_authentications_are_rate_limited(client, settings):
    for _ in range(settings.auth_failure_burst):
        response = client.get("/v1/agents", headers={"Authorization": "Bearer basil_x_wrong"})
        assert response.status_code == 401
    limited = client.get("/v1/agents", headers={"Authorization": "Bearer basil_x_wrong"})
    assert limited.status_code == 429
    assert int(limited.headers["Retry-After"]) >= 1
    assert limited.headers["content-type"] == "application/problem+json"
    # While the address is limited even a good key waits: guessing cannot go on in between.
    assert client.get("/v1/agents", headers=ADMIN).status_code == 429


def test_prod_cors_is_off_unless_origins_are_configured(settings):
    preflight = {
        "Origin": "https://evil.example",
        "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "authorization",
    }
    with TestClient(create_app(settings)) as client:
        response = client.options("/v1/campaigns", headers=preflight)
        assert "access-control-allow-origin" not in response.headers
        response = client.get("/v1/agents", headers={**ADMIN, "Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in response.headers
    allowed = settings.model_copy(update={"cors_origins": ["https://lab.example"]})
    with TestClient(create_app(allowed)) as client:
        response = client.options(
            "/v1/campaigns", headers={**preflight, "Origin": "https://lab.example"}
        )
        assert response.headers["access-control-allow-origin"] == "https://lab.example"
        response = client.options("/v1/campaigns", headers=preflight)
        assert "access-control-allow-origin" not in response.headers


# --- against a real server: the body limit as streamed over a socket, and its logs ------


@pytest.fixture(scope="module")
def generated_key_server(tmp_path_factory):
    """A real ``basil serve`` without BASIL_ADMIN_KEY (it generates and prints one), logging
    at debug level so that anything that might leak a secret is written."""
    with ServerProcess(
        tmp_path_factory.mktemp("secure"), env={"BASIL_ADMIN_KEY": "", "BASIL_LOG_LEVEL": "debug"}
    ) as server:
        printed = [
            line
            for line in server.log_path.read_text().splitlines()
            if "generated admin key" in line
        ]
        assert len(printed) == 1, server.log_tail()
        server.admin_key = printed[0].rsplit(" ", 1)[1]
        yield server


def pool_body(total_bytes: int) -> bytes:
    """A campaign over a pool of 10,000 candidates whose JSON is exactly ``total_bytes``."""
    names = [f"catalyst-{i:02d}-" + "x" * 680 for i in range(50)]
    space = {
        "parameters": [
            {"name": "temperature", "type": "continuous", "low": 280.0, "high": 400.0},
            {"name": "catalyst", "type": "categorical", "choices": names},
        ],
        "candidates": [
            {"temperature": 280.0 + (i % 1200) / 10, "catalyst": names[i % 50]}
            for i in range(10_000)
        ],
    }
    body = json.dumps(campaign_body(design_space=space), separators=(",", ":")).encode()
    assert len(body) <= total_bytes, len(body)
    return body + b" " * (total_bytes - len(body))  # JSON allows trailing whitespace


def chunks(body: bytes, size: int = 256 * 1024):
    for start in range(0, len(body), size):
        yield body[start : start + size]


def test_prod_body_limit_is_8_mib_streamed(generated_key_server):
    server = generated_key_server
    headers = {"Authorization": f"Bearer {server.admin_key}", "Content-Type": "application/json"}
    url = f"{server.base_url}/v1/campaigns"
    with httpx.Client(timeout=120) as http:
        exactly = pool_body(8 * MiB)
        accepted = http.post(url, headers=headers, content=exactly)
        assert accepted.status_code == 201, accepted.text[:500]
        assert len(accepted.json()["design_space"]["candidates"]) == 10_000
        over = pool_body(8 * MiB + 1)
        declared = http.post(url, headers=headers, content=over)
        assert declared.status_code == 413
        assert declared.headers["content-type"] == "application/problem+json"
        # Chunked, with no Content-Length: the limit is counted as the body streams in.
        streamed = http.post(url, headers=headers, content=chunks(over))
        assert streamed.request.headers.get("transfer-encoding") == "chunked"
        assert "content-length" not in streamed.request.headers
        assert streamed.status_code == 413
        assert http.post(url, headers=headers, content=chunks(exactly)).status_code == 201
        listed = http.get(url, headers=headers).json()["campaigns"]
    assert len(listed) == 2  # the rejected bodies wrote nothing


def test_prod_no_secret_in_logs(generated_key_server):
    server = generated_key_server
    admin_key = server.admin_key
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        admin = {"Authorization": f"Bearer {admin_key}"}
        created = http.post(
            "/v1/api-keys",
            headers=admin,
            json={"name": "robot", "project": "logs", "scopes": ["read"]},
        )
        assert created.status_code == 201
        key = created.json()["key"]
        secret = key.split("_", 2)[2]
        robot = {"Authorization": f"Bearer {key}"}
        assert http.get("/v1/campaigns", headers=robot).status_code == 200
        assert http.get("/v1/campaigns/nope", headers=robot).status_code == 404
        assert http.post("/v1/api-keys", headers=robot, json={}).status_code in (403, 422)
        wrong = {"Authorization": f"Bearer {key[:-2]}zz"}
        assert http.get("/v1/agents", headers=wrong).status_code == 401
    log = server.log_path.read_text()
    assert "GET /v1/campaigns" in log  # the access log is on: requests are logged, keys not
    assert log.count(admin_key) == 1  # the one-time print at first start
    assert key not in log and secret not in log and key[:-2] not in log
