"""Soak: 32 simulated robots (the ``lab`` simulator through the client, in threads) run four
campaigns against PostgreSQL for a bounded time, over a transport that randomly drops
connections, before a request is sent or after its answer was computed (a lost answer).
Every post is retried with its Idempotency-Key; at the end the counts reconcile exactly."""

from __future__ import annotations

import os
import random
import threading
import time
from collections import Counter

import httpx
import jax
import numpy as np
import pytest

from service.client import BasilClient, RetryPolicy
from simulators.fourier import Fourier
from simulators.lab import Lab
from tests.production.conftest import UNIT_BOX, postgres_only
from tests.production.test_prod_faults import assert_replay_matches

pytestmark = pytest.mark.integration
ROBOTS, CAMPAIGNS = 32, 4
SECONDS = float(os.environ.get("BASIL_SOAK_SECONDS", "30"))
DROP = 0.05  # chance that a request's connection drops


class FlakyTransport(httpx.HTTPTransport):
    """Drops a connection at random: half before sending, half after the server answered."""

    def __init__(self, rng: random.Random, counts: Counter, lock: threading.Lock):
        super().__init__()
        self._rng, self._counts, self._lock = rng, counts, lock

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        roll = self._rng.random()
        if roll < DROP / 2:
            with self._lock:
                self._counts["dropped before sending"] += 1
            raise httpx.ConnectError("simulated disconnect", request=request)
        response = super().handle_request(request)
        if roll < DROP:
            response.read()
            response.close()
            with self._lock:
                self._counts["answer lost"] += 1
            raise httpx.ReadError("simulated lost answer", request=request)
        return response


class SharedLab:
    """One lab per campaign, its robots taking turns at it; results come back in
    completion order, to whichever robot polls first."""

    def __init__(self, seed: int):
        self.lab = Lab(Fourier(dims=2), jax.random.key(seed), failure_rate=0.15, noise=0.01)
        self.lock = threading.Lock()
        self.clock = 0.0

    def run(self, experiments: list[dict]) -> list[tuple[str, float | None]]:
        with self.lock:
            for e in experiments:
                x = np.array([e["parameters"]["x0"], e["parameters"]["x1"]])
                self.lab.submit(e["id"], x, self.clock)
            self.clock += 0.5
            return self.lab.poll(self.clock)

    def drain(self) -> list[tuple[str, float | None]]:
        with self.lock:
            return self.lab.poll(float("inf"))


@postgres_only
def test_prod_soak_32_robots_with_disconnects(server):
    with BasilClient(server.base_url, server.admin_key) as admin:
        campaigns = [
            admin.create_campaign(
                name=f"soak {i}",
                agent="random",
                design_space=UNIT_BOX,
                budget=100_000,
                seed=i,
                objective={"name": "yield", "goal": "maximize"},
            )["id"]
            for i in range(CAMPAIGNS)
        ]
    labs = {cid: SharedLab(seed) for seed, cid in enumerate(campaigns)}
    lock = threading.Lock()
    faults: Counter = Counter()
    told: dict[str, Counter] = {cid: Counter() for cid in campaigns}
    proposed: dict[str, set[str]] = {cid: set() for cid in campaigns}
    errors: list[BaseException] = []
    deadline = time.monotonic() + SECONDS

    def tell(client: BasilClient, cid: str, results) -> None:
        for experiment_id, value in results:
            client.tell(cid, experiment_id, value)  # one key per logical call, kept on retry
            with lock:
                told[cid][experiment_id] += 1

    def robot(number: int) -> None:
        cid = campaigns[number % CAMPAIGNS]
        rng = random.Random(number)
        transport = FlakyTransport(rng, faults, lock)
        retry = RetryPolicy(attempts=12, base_delay=0.02, max_delay=0.5)
        try:
            with BasilClient(
                server.base_url, server.admin_key, retry=retry, transport=transport
            ) as client:
                while time.monotonic() < deadline:
                    experiments = client.propose(cid, rng.choice((1, 2)))["experiments"]
                    with lock:
                        proposed[cid].update(e["id"] for e in experiments)
                    tell(client, cid, labs[cid].run(experiments))
                tell(client, cid, labs[cid].drain())
        except BaseException as error:  # reported below; a robot must never give up
            errors.append(error)

    robots = [threading.Thread(target=robot, args=(i,)) for i in range(ROBOTS)]
    for thread in robots:
        thread.start()
    for thread in robots:
        thread.join(SECONDS + 300)
    assert not errors, errors[:3]
    assert faults["answer lost"] > 0 and faults["dropped before sending"] > 0, faults

    totals = Counter()
    with BasilClient(server.base_url, server.admin_key) as admin:
        for cid in campaigns:
            campaign = admin.get_campaign(cid)
            experiments = list(admin.iter_experiments(cid))
            history = list(admin.iter_history(cid))
            logged = Counter(o["experiment_id"] for o in history)
            failed = sum(o["failed"] for o in history)
            assert all(n == 1 for n in told[cid].values())  # each result told once...
            assert logged == told[cid]  # ...and logged exactly once
            assert {e["id"] for e in experiments} == proposed[cid] == set(logged)
            assert campaign["counts"]["pending"] == 0
            assert campaign["counts"]["completed"] + campaign["counts"]["failed"] == len(logged)
            assert campaign["counts"]["failed"] == failed
            assert admin.belief(cid)["step"] == len(logged) - failed
            assert_replay_matches(server, cid)
            totals.update(observations=len(logged), failed=failed)
    print(
        f"soak: {ROBOTS} robots, {SECONDS:.0f} s, {totals['observations']} observations "
        f"({totals['failed']} failed experiments), faults injected {dict(faults)}"
    )
