"""Schemathesis over the checked-in ``openapi.yaml`` against a real uvicorn server (in a
thread, on a free port, SQLite): no 5xx, and every response conforms to the contract.
The admin key authenticates every case; a seeded campaign (with pending, completed and
failed experiments and a job) makes most ``campaign_id``s real rows, so the handlers behind
the 404s are exercised too."""

from __future__ import annotations

import threading
import time
import zlib
from pathlib import Path

import httpx
import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, Phase, settings
from schemathesis.specs.openapi.checks import (
    negative_data_rejection,
    positive_data_acceptance,
)

from benchmarks.server_process import free_port
from service.app import create_app
from service.settings import Settings
from tests.service.conftest import campaign_body

ROOT = Path(__file__).resolve().parents[2]
ADMIN_KEY = "fuzz-admin-key"
EXAMPLES_PER_OPERATION = 68  # x 15 operations: over 1000 requests
MIN_REQUESTS = 1000

schema = schemathesis.openapi.from_path(ROOT / "openapi.yaml")
sent: list[str] = []
seeded: dict[str, str] = {}


@schema.hook
def map_case(context, case):
    """Point three cases in four at the seeded rows (the rest keep their random ids)."""
    if not seeded:
        return case
    for name, value in (case.path_parameters or {}).items():
        if name in seeded and zlib.crc32(str(value).encode()) % 4:
            case.path_parameters[name] = seeded[name]
    return case


@pytest.fixture(scope="module")
def base_url(tmp_path_factory):
    data = tmp_path_factory.mktemp("fuzz")
    app = create_app(
        Settings(
            data_dir=data,
            admin_key=ADMIN_KEY,
            job_poll_s=0.05,
            auth_failure_burst=1_000_000,
            log_level="warning",
        )
    )
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    _seed(url)
    yield url
    server.should_exit = True
    thread.join(30)


def _seed(url: str) -> None:
    headers = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with httpx.Client(base_url=url, headers=headers, timeout=60) as http:
        campaign = http.post("/v1/campaigns", json=campaign_body(budget=50)).json()
        cid = campaign["id"]
        experiments = http.post(f"/v1/campaigns/{cid}/proposals", json={"count": 4}).json()
        first, second, *_ = experiments["experiments"]
        observed = http.post(
            f"/v1/campaigns/{cid}/observations",
            json={
                "observations": [
                    {"experiment_id": first["id"], "value": 1.5},
                    {"experiment_id": second["id"], "failed": True},
                ]
            },
        )
        assert observed.status_code == 200, observed.text
        job = http.post(f"/v1/campaigns/{cid}/proposals", json={"count": 1, "async": True})
        assert job.status_code == 202, job.text
    seeded.update(
        campaign_id=cid, experiment_id=experiments["experiments"][2]["id"], job_id=job.json()["id"]
    )


@schema.parametrize()
@settings(
    max_examples=EXAMPLES_PER_OPERATION,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
    deadline=None,
    derandomize=True,
)
def test_prod_fuzz_contract(case, base_url):
    sent.append(case.operation.label)
    # Every check but two. A schema-valid request may still be refused with 422 for what a
    # schema cannot say (an agent that is not hosted, low above high, a forged cursor,
    # exactly one of experiment_id and parameters). And a schema-violating one is not always
    # refused: unknown query parameters are ignored, as HTTP servers do, and the admin key
    # sent with every case makes the "no Authorization" negatives valid again.
    case.call_and_validate(
        base_url=base_url,
        headers={"Authorization": f"Bearer {ADMIN_KEY}"},
        timeout=60,
        excluded_checks=[positive_data_acceptance, negative_data_rejection],
    )


def test_prod_fuzz_sent_enough_requests():
    """Runs after the fuzzing above (same module, file order)."""
    print(f"schemathesis: {len(sent)} generated requests over {len(set(sent))} operations")
    assert len(sent) >= MIN_REQUESTS, f"only {len(sent)} generated requests"
    assert len(set(sent)) == len(list(schema.get_all_operations()))
