"""Faults with real processes: SIGKILL of the API in the middle of proposals, SIGKILL of a
``basil worker`` in the middle of a job, PostgreSQL restarted under load. Afterwards every
acknowledged write is there exactly once, nothing is half-written, and the belief equals a
replay of the observation log."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import threading
import time
from collections import Counter

import httpx
import pytest

from service import jobs
from service.campaigns import replay
from service.client import BasilClient, BasilError, RetryPolicy
from service.db import Database
from tests.production.conftest import UNIT_BOX, postgres_only

pytestmark = pytest.mark.integration
BATCH = 4


def new_campaign(client: BasilClient, agent: str = "random", budget: int = 1000) -> str:
    return client.create_campaign(
        name=f"fault {agent}",
        agent=agent,
        design_space=UNIT_BOX,
        objective={"name": "yield", "goal": "maximize"},
        budget=budget,
        seed=11,
    )["id"]


def assert_replay_matches(server, cid: str) -> None:
    url = server.database_url or f"sqlite:///{server.data_dir / 'basil.db'}"
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url.split("://", 1)[1]
    db = Database.from_url(url)
    try:
        report = replay(db, cid)
    finally:
        db.dispose()
    assert report.identical, report


def test_prod_sigkill_mid_proposal_leaves_no_half_written_batch(server):
    with BasilClient(server.base_url, server.admin_key) as admin:
        cid = new_campaign(admin)
    acknowledged: list[list[str]] = []
    lock = threading.Lock()
    enough = threading.Event()

    def robot() -> None:
        with BasilClient(
            server.base_url, server.admin_key, retry=RetryPolicy(attempts=1)
        ) as client:
            while True:
                try:
                    answer = client.propose(cid, BATCH)
                except (httpx.TransportError, BasilError):
                    return
                with lock:
                    acknowledged.append([e["id"] for e in answer["experiments"]])
                    if len(acknowledged) >= 20:
                        enough.set()

    robots = [threading.Thread(target=robot) for _ in range(8)]
    for thread in robots:
        thread.start()
    assert enough.wait(120), server.log_tail()
    server.kill()  # eight robots are mid-request
    for thread in robots:
        thread.join(60)
    server.start()

    with BasilClient(server.base_url, server.admin_key) as admin:
        campaign = admin.get_campaign(cid)
        experiments = list(admin.iter_experiments(cid))
        pending = list(admin.iter_experiments(cid, status="pending"))
    # Every write was one whole proposal: one version, BATCH experiments, numbered 1..N.
    assert len(experiments) == BATCH * campaign["version"]
    assert sorted(e["number"] for e in experiments) == list(range(1, len(experiments) + 1))
    assert {e["id"] for e in experiments} >= {i for batch in acknowledged for i in batch}
    assert len(experiments) - BATCH * len(acknowledged) <= BATCH * 8  # at most one per robot
    assert campaign["counts"]["pending"] == len(pending) == len(experiments)
    assert_replay_matches(server, cid)


@postgres_only
def test_prod_sigkill_of_a_worker_mid_job_retries_it_once(server):
    with BasilClient(server.base_url, server.admin_key) as admin:
        # A GP agent in a fresh worker process compiles its planner first: seconds of work,
        # long enough to kill the worker while the job runs.
        cid = new_campaign(admin, agent="gp-ei")
        for i in range(3):
            admin.observe(cid, [{"parameters": {"x0": i / 3, "x1": 0.5}, "value": float(i)}])
        doomed = server.start_worker()
        job = admin.submit_proposal_job(cid, BATCH)
        deadline = time.monotonic() + 120
        while (state := admin.get_job(job["id"]))["status"] == "queued":
            assert time.monotonic() < deadline, server.log_tail()
            time.sleep(0.05)
        assert state["status"] == "running", state  # not finished yet: the kill is mid-job
        doomed.kill()
        doomed.wait()
        assert admin.get_job(job["id"])["status"] == "running"

        server.start_worker()
        time.sleep(3)  # the killed worker's heartbeat is now older than the threshold below
        app = jobs.procrastinate_app(server.database_url)

        async def retry() -> int:
            async with app.open_async():
                return await jobs.retry_stalled_jobs(app, seconds_since_heartbeat=2.5)

        assert asyncio.run(retry()) == 1  # what the workers' periodic task does each minute
        app.basil_db.dispose()
        done = admin.wait_job(job["id"], timeout=180)
        assert done["attempts"] == 2
        experiments = list(admin.iter_experiments(cid, status="pending"))
    # Completed once: exactly one batch written, all from this job, and it is the job's result.
    assert sorted(e["id"] for e in experiments) == sorted(
        e["id"] for e in done["result"]["experiments"]
    )
    assert len(experiments) == BATCH and {e["job_id"] for e in experiments} == {job["id"]}
    assert_replay_matches(server, cid)


@contextlib.contextmanager
def restored_postgres():
    """Whatever happens in the test, the cluster is online afterwards."""
    try:
        yield
    finally:
        status = subprocess.run(
            ["pg_lsclusters", "--no-header", "15", "main"], capture_output=True, text=True
        )
        if "online" not in status.stdout:
            subprocess.run(
                ["pg_ctlcluster", "--skip-systemctl-redirect", "15", "main", "start"],
                check=False,
                timeout=120,
            )


@postgres_only
def test_prod_postgres_restart_under_load(server):
    with BasilClient(server.base_url, server.admin_key) as admin:
        cid = new_campaign(admin)
        experiments = [e for _ in range(6) for e in admin.propose(cid, 8)["experiments"]]
    acknowledged: Counter = Counter()
    probes: Counter = Counter()
    lock = threading.Lock()
    stop = threading.Event()

    errors: list[BaseException] = []

    def robot(share: list[dict]) -> None:
        # Patient enough to outlast the restart: a post in flight when the database went away
        # committed nothing, key included, so its retry with the same key simply runs.
        retry = RetryPolicy(attempts=60, base_delay=0.1, max_delay=1.0)
        try:
            with BasilClient(server.base_url, server.admin_key, retry=retry) as client:
                for i, experiment in enumerate(share):
                    client.observe(
                        cid,
                        [{"experiment_id": experiment["id"], "value": float(i)}],
                        idempotency_key=f"pg-restart-{experiment['id']}",
                    )
                    with lock:
                        acknowledged[experiment["id"]] += 1
                    time.sleep(0.05)
        except BaseException as error:  # reported below
            errors.append(error)

    def probe() -> None:  # no retries: what a client sees while the database is away
        with httpx.Client(
            base_url=server.base_url,
            timeout=10,
            headers={"Authorization": f"Bearer {server.admin_key}"},
        ) as http:
            while not stop.is_set():
                response = http.get(f"/v1/campaigns/{cid}")
                with lock:
                    probes[response.status_code] += 1
                if response.status_code == 503:
                    assert response.headers["content-type"] == "application/problem+json"
                    assert "Retry-After" in response.headers
                time.sleep(0.02)

    robots = [threading.Thread(target=robot, args=(experiments[i::8],)) for i in range(8)]
    prober = threading.Thread(target=probe)
    with restored_postgres():
        prober.start()
        for thread in robots:
            thread.start()
        time.sleep(1.0)
        subprocess.run(
            ["pg_ctlcluster", "--skip-systemctl-redirect", "15", "main", "restart"],
            check=True,
            timeout=120,
        )
        for thread in robots:
            thread.join(300)
        stop.set()
        prober.join(30)
    assert not any(thread.is_alive() for thread in robots)
    assert not errors, errors[:3]
    assert probes[503] >= 1 and probes[200] >= 1, probes
    assert set(probes) <= {200, 503}, probes  # failed cleanly: never a 500
    with BasilClient(server.base_url, server.admin_key) as admin:
        history = list(admin.iter_history(cid))
        pending = {e["id"] for e in admin.iter_experiments(cid, status="pending")}
        completed = {e["id"] for e in admin.iter_experiments(cid, status="completed")}
        step = admin.belief(cid)["step"]
    logged = Counter(o["experiment_id"] for o in history)
    assert set(acknowledged) == {e["id"] for e in experiments}
    assert all(count == 1 for count in logged.values()) and set(logged) == set(acknowledged)
    assert not pending & completed and completed == set(logged) and step == len(logged)
    assert_replay_matches(server, cid)
