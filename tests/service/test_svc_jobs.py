"""Jobs: one function wherever it runs; a result written once; retries after a death."""

from __future__ import annotations

import asyncio

import pytest
from sqlalchemy import func, select, text, update

from service import jobs
from service.models import Experiment, Job
from service.schemas import ProposalRequest
from service.security import Principal
from tests.service.conftest import make_campaign


def _admin(client) -> Principal:
    runtime = client.app.state.runtime
    return runtime.auth.authenticate(runtime.db, "test-admin-key")


def _pending(db, campaign_id: str) -> int:
    with db.read() as session:
        return session.scalar(
            select(func.count())
            .select_from(Experiment)
            .where(Experiment.campaign_id == campaign_id, Experiment.status == "pending")
        )


def test_a_job_left_running_by_a_dead_worker_is_rerun_and_completes_once(client, db):
    client.app.state.runtime.worker.stop()
    campaign = make_campaign(client)
    job = jobs.enqueue_proposal(
        db, _admin(client), campaign["id"], ProposalRequest(count=2), use_procrastinate=False
    )
    with db.write() as session:  # as if a worker had claimed it and died
        session.execute(update(Job).where(Job.id == job["id"]).values(status="running", attempts=1))
    jobs.run_job(db, job["id"])
    jobs.run_job(db, job["id"])  # a duplicate delivery changes nothing
    done = jobs.get_job(db, _admin(client), job["id"])
    assert done["status"] == "succeeded" and done["attempts"] == 2
    assert _pending(db, campaign["id"]) == 2


def test_a_cancelled_job_writes_no_result(client, db):
    client.app.state.runtime.worker.stop()
    campaign = make_campaign(client)
    admin = _admin(client)
    job = jobs.enqueue_proposal(
        db, admin, campaign["id"], ProposalRequest(count=2), use_procrastinate=False
    )
    assert jobs.cancel_job(db, admin, job["id"])["status"] == "cancelled"
    jobs.run_job(db, job["id"])
    assert jobs.get_job(db, admin, job["id"])["status"] == "cancelled"
    assert _pending(db, campaign["id"]) == 0


def _drain(url: str) -> None:
    """Run a procrastinate worker until the queue is empty."""
    app = jobs.procrastinate_app(url)
    app.run_worker(
        queues=[jobs.QUEUE], wait=False, install_signal_handlers=False, listen_notify=False
    )
    app.basil_db.dispose()


def test_procrastinate_worker_runs_a_deferred_job(client, db, settings):
    if settings.is_sqlite:
        pytest.skip("procrastinate needs PostgreSQL")
    client.app.state.runtime.worker.stop()
    campaign = make_campaign(client)
    admin = _admin(client)
    job = jobs.enqueue_proposal(
        db, admin, campaign["id"], ProposalRequest(count=3), use_procrastinate=True
    )
    app = jobs.procrastinate_app(settings.url)
    with app.open():
        app.run_worker(
            queues=[jobs.QUEUE], wait=False, install_signal_handlers=False, listen_notify=False
        )
    app.basil_db.dispose()
    done = jobs.get_job(db, admin, job["id"])
    assert done["status"] == "succeeded" and len(done["result"]["experiments"]) == 3
    assert _pending(db, campaign["id"]) == 3


def test_procrastinate_job_of_a_dead_worker_is_retried_and_completes_once(client, db, settings):
    if settings.is_sqlite:
        pytest.skip("procrastinate needs PostgreSQL")
    client.app.state.runtime.worker.stop()
    campaign = make_campaign(client)
    admin = _admin(client)
    job = jobs.enqueue_proposal(
        db, admin, campaign["id"], ProposalRequest(count=2), use_procrastinate=True
    )
    with db.write() as session:  # a worker fetched it, started planning and died
        dead = session.execute(
            text(
                "INSERT INTO procrastinate_workers (last_heartbeat) "
                "VALUES (NOW() - INTERVAL '1 hour') RETURNING id"
            )
        ).scalar_one()
        session.execute(
            text("UPDATE procrastinate_jobs SET status = 'doing', worker_id = :w"), {"w": dead}
        )
        session.execute(update(Job).where(Job.id == job["id"]).values(status="running", attempts=1))
    app = jobs.procrastinate_app(settings.url)

    async def recover() -> int:
        async with app.open_async():
            return await jobs.retry_stalled_jobs(app)

    assert asyncio.run(recover()) == 1
    app.basil_db.dispose()
    _drain(settings.url)
    done = jobs.get_job(db, admin, job["id"])
    assert done["status"] == "succeeded" and done["attempts"] == 2
    assert _pending(db, campaign["id"]) == 2
