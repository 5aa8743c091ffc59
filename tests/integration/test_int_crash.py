"""SIGKILL of the server in the middle of ingestion loses nothing that was acknowledged."""

from __future__ import annotations

import threading
import uuid
from collections import Counter

import httpx
import pytest

from service.client import BasilClient, BasilError, RetryPolicy

pytestmark = pytest.mark.integration

ROBOTS = 8
EXPERIMENTS = 96
KILL_AFTER = 30  # acknowledged observations before the kill


def test_sigkill_mid_ingestion_loses_nothing_acknowledged(server, admin, new_campaign):
    campaign = new_campaign(budget=EXPERIMENTS)
    cid = campaign["id"]
    experiments = [e for _ in range(EXPERIMENTS // 16)
                   for e in admin.propose(cid, 16)["experiments"]]
    work = [(e["id"], float(i), uuid.uuid4().hex) for i, e in enumerate(experiments)]
    acknowledged: list[tuple[str, float]] = []
    lock = threading.Lock()
    enough = threading.Event()

    def robot(share: list[tuple[str, float, str]]) -> None:
        # No retries: a post either comes back acknowledged or fails with the server.
        with BasilClient(server.base_url, server.admin_key,
                         retry=RetryPolicy(attempts=1)) as client:
            for experiment_id, value, key in share:
                try:
                    client.observe(cid, [{"experiment_id": experiment_id, "value": value}],
                                   idempotency_key=key)
                except (httpx.TransportError, BasilError):
                    return
                with lock:
                    acknowledged.append((experiment_id, value))
                    if len(acknowledged) >= KILL_AFTER:
                        enough.set()

    robots = [threading.Thread(target=robot, args=(work[i::ROBOTS],)) for i in range(ROBOTS)]
    for thread in robots:
        thread.start()
    assert enough.wait(120), server.log_tail()
    server.kill()
    for thread in robots:
        thread.join(60)
    assert len(acknowledged) < EXPERIMENTS, "the kill came too late to test anything"

    server.start()
    history = list(admin.iter_history(cid))
    logged = Counter(o["experiment_id"] for o in history)
    values = {o["experiment_id"]: o["value"] for o in history}
    for experiment_id, value in acknowledged:
        assert logged[experiment_id] == 1 and values[experiment_id] == value
    assert all(count == 1 for count in logged.values())
    _assert_consistent(admin, cid, logged)

    # Every robot now resends all of its work with its original keys: the acknowledged posts
    # are answered again and change nothing, the rest land once. A post in flight at the kill
    # committed nothing, its key included, so nothing is left refused.
    with BasilClient(server.base_url, server.admin_key,
                     retry=RetryPolicy(attempts=1)) as resend:
        for experiment_id, value, key in work:
            ack = resend.observe(cid, [{"experiment_id": experiment_id, "value": value}],
                                 idempotency_key=key)
            assert [o["experiment_id"] for o in ack["observations"]] == [experiment_id]
    history = list(admin.iter_history(cid))
    assert sorted((o["experiment_id"], o["value"]) for o in history) == sorted(
        (experiment_id, value) for experiment_id, value, _ in work)
    _assert_consistent(admin, cid, Counter(o["experiment_id"] for o in history))


def _assert_consistent(admin, cid: str, logged: Counter) -> None:
    """The experiment table agrees with the log, and the belief has absorbed exactly it."""
    pending = {e["id"] for e in admin.iter_experiments(cid, status="pending")}
    completed = {e["id"] for e in admin.iter_experiments(cid, status="completed")}
    assert not pending & completed
    assert completed == set(logged)
    assert len(pending) + len(completed) == EXPERIMENTS
    assert admin.belief(cid)["step"] == sum(logged.values())
