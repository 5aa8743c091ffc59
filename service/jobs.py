"""Asynchronous jobs. A job is a row in ``jobs``; one function, ``run_job``, executes it
wherever it runs: in an in-process worker thread on SQLite, or in ``basil worker``
processes fed by procrastinate on PostgreSQL. The procrastinate job is deferred in the
same transaction that inserts the row, so no committed job is ever left undispatched.

A job's result is written once: the proposal and the ``succeeded`` status commit together,
and only while the row is still ``running`` (a cancelled or finished job writes nothing).
A worker that dies leaves the row ``running``; procrastinate's stalled-job recovery (or,
in process, the requeue at start) runs it again."""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

from sqlalchemy import select, text, update
from sqlalchemy.orm import Session

from service import campaigns
from service.db import Database
from service.errors import Problem
from service.idempotency import Claim
from service.models import Campaign, Job, new_id, utcnow
from service.schemas import JobOut, ProposalRequest
from service.security import Principal

log = logging.getLogger("basil.jobs")
QUEUE = "basil"
TASK = "basil.run_job"
FINISHED = ("succeeded", "failed", "cancelled")


def job_out(job: Job) -> dict[str, Any]:
    return JobOut.model_validate(job, from_attributes=True).model_dump(mode="json")


def _defer_procrastinate(session: Session, job_id: str, campaign_id: str) -> None:
    """Queue the procrastinate job inside our transaction (its SQL API, not a second
    connection). The lock keeps one planner run per campaign at a time."""
    session.execute(
        text(
            "SELECT procrastinate_defer_jobs_v1(ARRAY[ROW(:queue, :task, 0, :lock, NULL, "
            "CAST(:args AS jsonb), NULL)::procrastinate_job_to_defer_v1])"
        ),
        {
            "queue": QUEUE,
            "task": TASK,
            "lock": f"campaign:{campaign_id}",
            "args": json.dumps({"job_id": job_id}),
        },
    )


def enqueue_proposal(
    db: Database,
    principal: Principal,
    campaign_id: str,
    request: ProposalRequest,
    use_procrastinate: bool,
    claim: Claim | None = None,
) -> dict[str, Any]:
    with db.write() as session:
        campaigns.writable(session, campaign_id, campaigns.scope_of(principal))
        if claim:
            claim.check(session)
        job = Job(
            id=new_id(),
            campaign_id=campaign_id,
            kind="propose",
            request=request.model_dump(by_alias=True),
            status="queued",
            attempts=0,
            created_by=principal.name,
        )
        session.add(job)
        session.flush()
        if use_procrastinate:
            _defer_procrastinate(session, job.id, campaign_id)
        out = job_out(job)
        if claim:
            claim.take(session, 202, out)
    return out


def get_job(db: Database, principal: Principal, job_id: str) -> dict[str, Any]:
    with db.read() as session:
        return job_out(_visible_job(session, principal, job_id, lock=False))


def _visible_job(session: Session, principal: Principal, job_id: str, lock: bool) -> Job:
    stmt = select(Job).where(Job.id == job_id)
    scope = campaigns.scope_of(principal)
    if scope is not None:
        stmt = stmt.join(Campaign, Campaign.id == Job.campaign_id).where(
            Campaign.project_id == scope
        )
    if lock:
        stmt = stmt.with_for_update(of=Job)
    job = session.scalars(stmt).one_or_none()
    if job is None:
        raise Problem(404, "job-not-found", f"no job {job_id!r}")
    return job


def cancel_job(db: Database, principal: Principal, job_id: str) -> dict[str, Any]:
    """A queued or running job ends ``cancelled``; a running planner's result is dropped."""
    with db.write() as session:
        job = _visible_job(session, principal, job_id, lock=True)
        if job.status in FINISHED:
            raise Problem(
                409, "job-finished", f"job {job_id} is already {job.status}", job=job_out(job)
            )
        job.status, job.finished_at = "cancelled", utcnow()
        return job_out(job)


def _start(db: Database, job_id: str) -> Job | None:
    with db.write() as session:
        job = session.get(Job, job_id, with_for_update=True)
        if job is None or job.status in FINISHED:
            return None
        job.status, job.attempts, job.started_at = "running", job.attempts + 1, utcnow()
        return job


def _fail(db: Database, job_id: str, error: dict[str, Any]) -> None:
    with db.write() as session:
        job = session.get(Job, job_id, with_for_update=True)
        if job is not None and job.status == "running":
            job.status, job.error, job.finished_at = "failed", error, utcnow()


def run_job(db: Database, job_id: str) -> None:
    """Execute one job to its end. Safe to call again for the same job (retries)."""
    job = _start(db, job_id)
    if job is None:
        return
    request = ProposalRequest.model_validate(job.request)
    try:
        campaigns.propose(
            db, job.campaign_id, request, proposed_by=job.created_by, project_id=None, job_id=job.id
        )
    except campaigns.JobGone:
        log.info("job %s was cancelled while planning; result dropped", job_id)
    except Problem as problem:
        _fail(db, job_id, problem.body())
    except Exception:
        log.exception("job %s failed", job_id)
        _fail(db, job_id, Problem(500, "job-error", "the planner failed; see server logs").body())


class InProcessWorker:
    """Runs queued jobs in a background thread (the embedded SQLite deployment). Jobs left
    ``running`` by a previous process are requeued at start: on SQLite one process serves."""

    def __init__(self, db: Database, poll_s: float = 1.0):
        self._db = db
        self._poll_s = poll_s
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        with self._db.write() as session:
            session.execute(update(Job).where(Job.status == "running").values(status="queued"))
        self._thread = threading.Thread(target=self._loop, name="basil-jobs", daemon=True)
        self._thread.start()

    def notify(self) -> None:
        self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _next(self) -> str | None:
        with self._db.read() as session:
            return session.scalar(
                select(Job.id).where(Job.status == "queued").order_by(Job.created_at).limit(1)
            )

    def run_pending(self) -> int:
        """Run queued jobs until none is left; returns how many ran."""
        ran = 0
        while not self._stop.is_set() and (job_id := self._next()) is not None:
            run_job(self._db, job_id)
            ran += 1
        return ran

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.run_pending()
            except Exception:
                log.exception("in-process worker iteration failed")
            self._wake.wait(self._poll_s)
            self._wake.clear()


async def retry_stalled_jobs(app, seconds_since_heartbeat: float = 30.0) -> int:
    """Put jobs of workers that stopped sending heartbeats back in the queue; ``run_job``
    finds their rows ``running`` and runs them again. Returns how many were retried."""
    stalled = await app.job_manager.get_stalled_jobs(
        task_name=TASK, seconds_since_heartbeat=seconds_since_heartbeat
    )
    for job in stalled:
        log.warning("retrying stalled procrastinate job %s", job.id)
        await app.job_manager.retry_job(job)
    return len(stalled)


def procrastinate_app(database_url: str):
    """The procrastinate app for ``basil worker``: one task that runs ``run_job``, and a
    periodic task that retries jobs of workers that stopped sending heartbeats."""
    import procrastinate
    from sqlalchemy.engine import make_url

    conninfo = (
        make_url(database_url).set(drivername="postgresql").render_as_string(hide_password=False)
    )
    app = procrastinate.App(connector=procrastinate.PsycopgConnector(conninfo=conninfo))
    db = Database.from_url(database_url)

    @app.task(name=TASK, queue=QUEUE)
    def run(job_id: str) -> None:
        run_job(db, job_id)

    @app.periodic(cron="* * * * *", periodic_id="basil-stalled")
    @app.task(name="basil.retry_stalled", queue=QUEUE, queueing_lock="basil-stalled")
    async def retry_stalled(timestamp: int) -> None:
        await retry_stalled_jobs(app)

    app.basil_db = db
    return app
