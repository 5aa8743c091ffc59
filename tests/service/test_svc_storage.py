"""Schema, migrations and the observation log as the source of truth."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import event, inspect, text
from typer.testing import CliRunner

from service.campaigns import replay
from service.cli import app as cli
from service.db import alembic_config, include_object, make_engine, upgrade
from service.models import Base
from service.openapi import contract
from tests.service.conftest import ADMIN, campaign_body, make_campaign, propose, space


def test_models_and_migrations_agree(database_url):
    upgrade(database_url)
    engine = make_engine(database_url)
    with engine.connect() as conn:
        context = MigrationContext.configure(
            conn, opts={"compare_type": True, "include_object": include_object}
        )
        assert compare_metadata(context, Base.metadata) == []
    engine.dispose()


def test_upgrade_keeps_data_of_a_database_created_by_the_first_revision(database_url):
    config = alembic_config(database_url)
    command.upgrade(config, "0001")
    engine = make_engine(database_url)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO projects (id, name, created_at) "
                "VALUES ('p1', 'old-lab', CURRENT_TIMESTAMP)"
            )
        )
        for key, status, body in (("answered", 201, '{"version": 3}'), ("leased", None, None)):
            conn.execute(
                text(
                    "INSERT INTO idempotency_records (scope, key, fingerprint, owner, "
                    "lease_until, response_status, response_body, created_at) VALUES "
                    "('k1', :key, 'f', 'o', CURRENT_TIMESTAMP, :status, :body, CURRENT_TIMESTAMP)"
                ),
                {"key": key, "status": status, "body": body},
            )
    upgrade(database_url)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT name FROM projects")).scalar_one() == "old-lab"
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar_one() == "0003"
        # A key still leased was never taken under the new rule; an answered one is kept.
        kept = conn.execute(text("SELECT key, response_status FROM idempotency_records")).all()
        assert [tuple(row) for row in kept] == [("answered", 201)]
        tables = set(inspect(conn).get_table_names())
    engine.dispose()
    assert {"campaigns", "observations", "belief_snapshots", "jobs"} <= tables
    assert ("procrastinate_jobs" in tables) == database_url.startswith("postgresql")


def test_replay_of_the_log_gives_the_stored_belief(client, db, settings, monkeypatch):
    campaign = make_campaign(client)
    batch = propose(client, campaign["id"], 4)
    url = f"/v1/campaigns/{campaign['id']}/observations"
    for i in (3, 1, 0):
        client.post(
            url,
            headers=ADMIN,
            json={"observations": [{"experiment_id": batch[i]["id"], "value": i / 3}]},
        )
    client.post(
        url,
        headers=ADMIN,
        json={"observations": [{"experiment_id": batch[2]["id"], "failed": True}]},
    )
    report = replay(db, campaign["id"])
    assert report.identical and report.step == report.stored_step == 3
    with db.write() as session:  # corrupt the cache: replay must notice
        session.execute(text("UPDATE observations SET value = 5.0 WHERE seq = 1"))
    assert not replay(db, campaign["id"]).identical
    monkeypatch.setenv("BASIL_DATABASE_URL", settings.url)
    result = CliRunner().invoke(cli, ["campaign", "replay", campaign["id"]])
    assert result.exit_code == 1 and "DIFFERENT" in result.output


def test_openapi_yaml_is_current():
    with open(Path(__file__).parents[2] / "openapi.yaml") as handle:
        checked_in = json.loads(json.dumps(yaml.safe_load(handle)))
    assert checked_in == contract(), "openapi.yaml is stale: run `basil openapi`"


def test_requests_of_a_known_campaign_leave_its_design_space_unread(client, db):
    """A pool's design space can be a megabyte of JSON: once the process knows the
    campaign, proposing, observing and cancelling never select it; listing and reading
    the campaign still return it whole."""
    body = campaign_body(design_space=space(pool=200))
    cid = client.post("/v1/campaigns", headers=ADMIN, json=body).json()["id"]
    first = client.post(f"/v1/campaigns/{cid}/proposals", headers=ADMIN, json={"count": 2})
    assert first.status_code == 201, first.text  # the process now knows the campaign
    statements: list[str] = []

    def record(conn, cursor, statement, *args):
        statements.append(statement)

    event.listen(db.engine, "before_cursor_execute", record)
    try:
        url = f"/v1/campaigns/{cid}"
        experiments = client.post(f"{url}/proposals", headers=ADMIN, json={"count": 2}).json()
        one, two = (e["id"] for e in experiments["experiments"])
        observed = {"observations": [{"experiment_id": one, "value": 0.5}]}
        assert client.post(f"{url}/observations", headers=ADMIN, json=observed).status_code == 200
        assert client.post(f"{url}/experiments/{two}/cancel", headers=ADMIN).status_code == 200
    finally:
        event.remove(db.engine, "before_cursor_execute", record)
    assert statements and not [s for s in statements if "design_space" in s]
    (listed,) = client.get("/v1/campaigns", headers=ADMIN).json()["campaigns"]
    assert len(listed["design_space"]["candidates"]) == 200
    assert client.get(f"/v1/campaigns/{cid}", headers=ADMIN).json() == listed
