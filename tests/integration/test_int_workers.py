"""``basil serve --workers 2`` (PostgreSQL): two API processes behind one port, and a worker
that stops answering for longer than uvicorn's default 5 s health check is kept, not killed
and replaced (a worker compiling its planners on a busy machine looked hung to uvicorn, and
each replacement compiled again: a restart loop)."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from benchmarks.server_process import ServerProcess, scratch_postgres_database
from service.client import BasilClient
from tests.integration.conftest import BOX, POSTGRES_URL

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not POSTGRES_URL, reason="several workers need PostgreSQL"),
]
PAUSE_S = 8.0  # past uvicorn's default health-check timeout of 5 s


def api_workers(parent: int) -> list[int]:
    """The pids of uvicorn's worker processes (``multiprocessing`` spawns them as children;
    its resource tracker is a child too, and is left out)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            command = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == parent and b"resource_tracker" not in command:
            pids.append(int(stat.parent.name))
    return sorted(pids)


def test_two_workers_serve_and_a_paused_one_is_not_replaced(tmp_path):
    env = {"BASIL_WARM_UP": "false"}
    with (
        scratch_postgres_database(POSTGRES_URL) as url,
        ServerProcess(tmp_path, url, env=env, api_workers=2) as server,
    ):
        workers = api_workers(server.process.pid)
        assert len(workers) == 2, workers
        os.kill(workers[0], signal.SIGSTOP)
        time.sleep(PAUSE_S)
        with contextlib.suppress(ProcessLookupError):  # gone if the supervisor killed it
            os.kill(workers[0], signal.SIGCONT)
        time.sleep(1.0)  # the supervisor's next round of health checks
        assert api_workers(server.process.pid) == workers
        assert "died" not in server.log_path.read_text()

        with BasilClient(server.base_url, server.admin_key, timeout=60.0) as client:
            cid = client.create_campaign(
                name="two workers", agent="random", design_space=BOX,
                objective={"name": "y", "goal": "maximize"}, budget=100, seed=3,
            )["id"]  # fmt: skip

        def propose(_: int) -> str:
            with BasilClient(server.base_url, server.admin_key, timeout=60.0) as own:
                return own.propose(cid, 1)["experiments"][0]["id"]

        with ThreadPoolExecutor(8) as pool:
            ids = list(pool.map(propose, range(16)))
        assert len(set(ids)) == 16  # every proposal its own experiment (the kernel spreads the
        # connections over both processes; which one served each is not checked)
