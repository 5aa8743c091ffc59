"""Concurrent writers on one campaign, on a real database, from several threads."""

from __future__ import annotations

import threading
import time

from fastapi.testclient import TestClient
from sqlalchemy import select

from service import campaigns
from service.app import create_app
from service.db import FifoLock
from service.errors import Problem
from service.models import Experiment
from service.schemas import ObservationItem, ProposalRequest
from tests.service.conftest import ADMIN, make_campaign, propose, space


def _together(n: int, work) -> list:
    barrier, results = threading.Barrier(n), [None] * n

    def run(i: int) -> None:
        barrier.wait()
        try:
            results[i] = work(i)
        except Exception as error:  # collected and checked by the caller
            results[i] = error

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def test_concurrent_proposals_never_hand_out_a_pending_slot_twice(client, db):
    campaign = make_campaign(client, design_space=space(pool=40))
    request = ProposalRequest(count=3)
    results = _together(
        6,
        lambda i: campaigns.propose(
            db, campaign["id"], request, proposed_by=f"thread-{i}", project_id=None
        ),
    )
    assert all(isinstance(r, dict) for r in results), results
    indices = [e["candidate_index"] for r in results for e in r["experiments"]]
    assert len(indices) == len(set(indices)) == 18
    assert sorted(r["version"] for r in results) == list(range(1, 7))
    with db.read() as session:
        numbers = session.scalars(
            select(Experiment.number).where(Experiment.campaign_id == campaign["id"])
        ).all()
    assert sorted(numbers) == list(range(1, 19))


def test_concurrent_results_for_one_experiment_complete_it_once(client, db):
    campaign = make_campaign(client)
    [experiment] = propose(client, campaign["id"], 1)
    principal = client.app.state.runtime.auth.authenticate
    with db.read() as session:
        admin = principal(session, ADMIN["Authorization"].split()[1])
    item = [ObservationItem(experiment_id=experiment["id"], value=1.0)]
    results = _together(4, lambda i: campaigns.observe(db, admin, campaign["id"], item))
    wins = [r for r in results if isinstance(r, dict)]
    conflicts = [r for r in results if isinstance(r, Problem) and r.status == 409]
    assert len(wins) == 1 and len(conflicts) == 3


def test_the_sqlite_write_lock_serves_its_waiters_first_come_first_served():
    """A holder that releases and asks again queues behind the threads already waiting (a
    plain lock lets the running thread take it straight back)."""
    lock, order, queued = FifoLock(), [], threading.Event()

    def holder() -> None:
        with lock:
            queued.wait(timeout=30)
        with lock:
            order.append("holder again")

    def waiter(name: str) -> None:
        with lock, lock:  # reentrant
            order.append(name)

    first = threading.Thread(target=holder)
    first.start()
    while lock._owner is None:
        time.sleep(0.001)
    waiters = []
    for i in range(3):
        waiters.append(threading.Thread(target=waiter, args=(f"waiter {i}",)))
        waiters[-1].start()
        deadline = time.monotonic() + 30
        while len(lock._waiters) < i + 1 and time.monotonic() < deadline:
            time.sleep(0.001)
    queued.set()
    for t in [first, *waiters]:
        t.join(timeout=30)
    assert order == ["waiter 0", "waiter 1", "waiter 2", "holder again"]


def test_routes_run_no_more_than_request_threads_at_once(settings, monkeypatch):
    """Six clients at once on a server of two request threads: two run, the rest queue."""
    running, peak, guard = [0], [0], threading.Lock()
    read = campaigns.get_campaign

    def slow_read(*args):
        with guard:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.1)
        with guard:
            running[0] -= 1
        return read(*args)

    settings = settings.model_copy(update={"request_threads": 2})
    with TestClient(create_app(settings)) as client:
        campaign = make_campaign(client)
        monkeypatch.setattr(campaigns, "get_campaign", slow_read)
        responses = _together(
            6, lambda i: client.get(f"/v1/campaigns/{campaign['id']}", headers=ADMIN)
        )
    assert [r.status_code for r in responses] == [200] * 6
    assert peak[0] == 2
