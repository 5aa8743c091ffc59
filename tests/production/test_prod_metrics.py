"""``/metrics``: the Prometheus series exist and move with a campaign."""

from __future__ import annotations

import gc

import jax
import jax.numpy as jnp
from prometheus_client.parser import text_string_to_metric_families

from tests.service.conftest import ADMIN, make_campaign, propose


def scrape(client) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    return {
        (sample.name, tuple(sorted(sample.labels.items()))): sample.value
        for family in text_string_to_metric_families(response.text)
        for sample in family.samples
    }


def value(samples, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def test_prod_metrics_move_with_a_campaign(client):
    before = scrape(client)
    campaign = make_campaign(client, agent="random", budget=6)
    cid = campaign["id"]
    experiments = propose(client, cid, 3)
    observations = [
        {"experiment_id": e["id"], "value": float(i)} for i, e in enumerate(experiments)
    ]
    observations[-1] = {"experiment_id": experiments[-1]["id"], "failed": True}
    response = client.post(
        f"/v1/campaigns/{cid}/observations",
        headers={**ADMIN, "Idempotency-Key": "metrics-1"},
        json={"observations": observations},
    )
    assert response.status_code == 200, response.text
    replayed = client.post(
        f"/v1/campaigns/{cid}/observations",
        headers={**ADMIN, "Idempotency-Key": "metrics-1"},
        json={"observations": observations},
    )
    assert replayed.status_code == 200
    client.get(f"/v1/campaigns/{cid}", headers=ADMIN)
    client.get("/no/such/path")
    after = scrape(client)

    def moved(name: str, **labels: str) -> float:
        return value(after, name, **labels) - value(before, name, **labels)

    # Latency per route template, never per raw path.
    route = "/v1/campaigns/{campaign_id}"
    assert (
        moved("basil_http_request_duration_seconds_count", method="GET", route=route, status="200")
        == 1
    )
    assert (
        moved(
            "basil_http_request_duration_seconds_count",
            method="POST",
            route="/v1/campaigns/{campaign_id}/observations",
            status="200",
        )
        == 2
    )
    assert (
        moved(
            "basil_http_request_duration_seconds_count",
            method="GET",
            route="<unmatched>",
            status="404",
        )
        == 1
    )
    assert not any(cid in dict(labels).get("route", "") for _, labels in after)
    # Planner: one call that planned three experiments.
    assert moved("basil_planner_batch_size_count", agent="random") == 1
    assert moved("basil_planner_batch_size_sum", agent="random") == 3
    assert moved("basil_planner_duration_seconds_count", agent="random") == 1
    # Ingestion counts the first post only: the idempotent replay writes nothing.
    assert moved("basil_observations_ingested_total", outcome="completed") == 2
    assert moved("basil_observations_ingested_total", outcome="failed") == 1
    assert ("basil_warm_up_running", ()) in after
    for status in ("queued", "running"):
        assert value(after, "basil_jobs", status=status) == 0
        assert ("basil_job_oldest_age_seconds", (("status", status),)) in after


def test_prod_metrics_job_queue_depth_and_age_from_the_table(client, db):
    from service.models import Job

    campaign = make_campaign(client)
    client.app.state.runtime.worker.stop()  # keep the job queued
    response = client.post(
        f"/v1/campaigns/{campaign['id']}/proposals", headers=ADMIN, json={"count": 1, "async": True}
    )
    assert response.status_code == 202
    with db.write() as session:  # backdate it: the gauge must report its age
        job = session.get(Job, response.json()["id"])
        job.created_at = job.created_at.replace(year=job.created_at.year - 1)
    samples = scrape(client)
    assert value(samples, "basil_jobs", status="queued") == 1
    assert value(samples, "basil_job_oldest_age_seconds", status="queued") > 364 * 86400


def test_prod_metrics_count_jax_compilations(client):
    before = value(scrape(client), "basil_jax_compilations_total")
    shape = (3, 17, 5)  # a shape no planner uses: this jit must compile
    jax.jit(lambda x: jnp.tanh(x) * 2.0 + 1.0)(jnp.ones(shape)).block_until_ready()
    after = scrape(client)
    assert value(after, "basil_jax_compilations_total") >= before + 1
    assert value(after, "basil_jax_compile_seconds_total") > 0


def test_prod_metrics_time_every_garbage_collection(client):
    """A full collection holds the GIL (0.25 s in a warmed-up server before the warm-up
    froze what it loaded): ``/metrics`` shows each one's pause by generation."""
    before = value(scrape(client), "basil_gc_pause_seconds_count", generation="2")
    gc.collect()
    after = scrape(client)
    assert value(after, "basil_gc_pause_seconds_count", generation="2") >= before + 1
    assert value(after, "basil_gc_pause_seconds_sum", generation="2") > 0
    assert ("basil_gc_frozen_objects", ()) in after
