"""End-to-end service benchmark over loopback HTTP against a real ``basil serve`` process.

    python benchmarks/service.py [--quick] --json PATH [--postgres-url URL] [--agents a,b]

Measures, on SQLite and (with ``--postgres-url`` or ``BASIL_TEST_POSTGRES_URL``) PostgreSQL:
- warm proposal latency p50/p99 per hosted agent, ``count`` 1 and 4, on a campaign holding
  ten observations (each proposal is cancelled afterwards, so every request plans the same
  problem and no shape grows), ``count`` 1 with 16 experiments left pending (which the
  agent must fantasise first), and ``count`` 1 over a pool of 10,000 candidates;
- observation ingestion: throughput and per-request p50/p99 with 1, 8 and 32 concurrent
  clients, one observation per request, each client on its own campaign ("separate") and
  all clients on one campaign ("shared": every write then queues on that campaign's lock).
Ratios compare each agent with ``random`` (and the pending and pool runs with the same
agent's plain run) and each ingestion run with one client on the same database.
Clients and server share this machine's cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

if __name__ == "__main__":
    # Run as a script, this folder would head sys.path and this file's name would hide the
    # ``service`` package: the repository root goes there instead.
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

from benchmarks.server_process import ServerProcess, scratch_postgres_database  # noqa: E402
from service.client import BasilClient, BasilError  # noqa: E402

BOX = {"parameters": [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0}
                      for i in range(3)]}
OBJECTIVE = {"name": "y", "goal": "maximize"}
# Issue 6. The proposal target was set for ``varibased`` at K = 64, depth 4 (its default
# then; each request now plans with its model card's default unless it names a budget);
# every hosted agent is held to it here so the table shows how far each one is.
TARGETS = {"ingestion_per_s_postgresql_32": 1000.0, "ingestion_p99_ms_postgresql_32": 50.0,
           "proposal_p50_ms_count_1": 25.0}


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = 1000.0 * np.asarray(seconds)
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def _campaign(client: BasilClient, agent: str, name: str, budget: int, candidates: int = 0) -> str:
    space = BOX
    if candidates:
        points = np.random.default_rng(0).uniform(size=(candidates, len(BOX["parameters"])))
        space = BOX | {"candidates": [{p["name"]: float(v) for p, v in
                                       zip(BOX["parameters"], row, strict=True)}
                                      for row in points]}
    return client.create_campaign(name=name, agent=agent, design_space=space,
                                  objective=OBJECTIVE, budget=budget, seed=0)["id"]


def _box_agents(client: BasilClient, only: list[str] | None) -> list[str]:
    ids = [a["id"] for a in client.agents()["agents"] if only is None or a["id"] in only]
    box = []
    for agent in ids:  # an agent that cannot take a plain box (bandits, pools) is skipped
        try:
            _campaign(client, agent, f"probe {agent}", 10)
        except BasilError:  # the server's refusal is the answer
            continue
        box.append(agent)
    return box


# (count, pending experiments, pool candidates); the first two are each agent's plain runs
LATENCY_RUNS = ((1, 0, 0), (4, 0, 0), (1, 16, 0), (1, 0, 10_000))


def proposal_latency(
    client: BasilClient, agent: str, count: int, pending: int, candidates: int, repeats: int
) -> dict:
    cid = _campaign(client, agent, f"latency {agent} {count}", 10 + pending + repeats,
                    candidates)
    seed = client.propose(cid, 10)["experiments"]
    client.observe(cid, [{"experiment_id": e["id"], "value": float(np.sin(7 * i))}
                         for i, e in enumerate(seed)])
    if pending:
        client.propose(cid, pending)  # left running: every measured request plans around them
    seconds = []
    for i in range(3 + repeats):  # three warm-up requests compile and fill caches
        start = time.perf_counter()
        experiments = client.propose(cid, count)["experiments"]
        elapsed = time.perf_counter() - start
        if i >= 3:
            seconds.append(elapsed)
        for experiment in experiments:
            client.cancel_experiment(cid, experiment["id"])
    return {"agent": agent, "count": count, "pending": pending, "candidates": candidates,
            "requests": repeats, **_percentiles(seconds)}


def ingestion(server: ServerProcess, clients: int, shared: bool, per_client: int) -> dict:
    with BasilClient(server.base_url, server.admin_key) as admin:
        campaigns = [_campaign(admin, "random", "ingest", clients * per_client)] if shared \
            else [_campaign(admin, "random", "ingest", per_client) for _ in range(clients)]
        work = []
        for c in range(clients):
            cid = campaigns[0 if shared else c]
            experiments = admin.propose(cid, per_client)["experiments"]
            work.append([(cid, e["id"]) for e in experiments])
    latencies: list[list[float]] = [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def robot(index: int) -> None:
        with BasilClient(server.base_url, server.admin_key) as client:
            client.get_campaign(work[index][0][0])  # open the connection, warm the key cache
            barrier.wait()
            for n, (cid, experiment_id) in enumerate(work[index]):
                start = time.perf_counter()
                client.tell(cid, experiment_id, float(n))
                latencies[index].append(time.perf_counter() - start)

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    barrier.wait()
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - start
    total = clients * per_client
    return {"clients": clients, "campaigns": "shared" if shared else "separate",
            "observations": total, "seconds": wall, "per_s": total / wall,
            **_percentiles([s for robot_s in latencies for s in robot_s])}


def run_backend(
    backend: str, database_url: str | None, quick: bool, agents: list[str] | None,
    console: Console,
) -> dict:
    repeats = 20 if quick else 100
    per_run = 320 if quick else 3200  # observations per ingestion measurement
    with tempfile.TemporaryDirectory() as data_dir, \
            ServerProcess(Path(data_dir), database_url) as server, \
            BasilClient(server.base_url, server.admin_key, timeout=120) as client:
        console.log(f"{backend}: server up at {server.base_url}, warm-up done after "
                    f"{server.wait_for_warm_up():.1f} s more")
        latency = []
        for agent in _box_agents(client, agents):
            for count, pending, candidates in LATENCY_RUNS:
                latency.append({"backend": backend, **proposal_latency(
                    client, agent, count, pending, candidates, repeats)})
                console.log(f"{backend}: {agent} count {count}, {pending} pending, "
                            f"{candidates} candidates: {latency[-1]['p50_ms']:.1f} ms")
        ingest = []
        for clients, shared in ((1, False), (8, False), (32, False), (8, True), (32, True)):
            per_client = per_run // clients
            ingest.append({"backend": backend, **ingestion(server, clients, shared, per_client)})
            console.log(f"{backend}: {clients} clients {ingest[-1]['campaigns']}: "
                        f"{ingest[-1]['per_s']:.0f}/s")
    return {"proposal_latency": latency, "ingestion": ingest}


def add_ratios(results: dict) -> None:
    """Each agent's p50 over ``random``'s, and over its own plain run (no pending
    experiments, no pool); each ingestion rate over one client's."""
    latency = results["proposal_latency"]

    def p50(backend: str, agent: str, count: int, pending: int, pool: int) -> float | None:
        return next((r["p50_ms"] for r in latency if (r["backend"], r["agent"], r["count"],
                     r["pending"], r["candidates"]) == (backend, agent, count, pending, pool)),
                    None)

    for row in latency:
        base = p50(row["backend"], "random", row["count"], row["pending"], row["candidates"])
        row["p50_vs_random"] = row["p50_ms"] / base if base else None
        plain = p50(row["backend"], row["agent"], row["count"], 0, 0)
        varied = row["pending"] or row["candidates"]
        row["p50_vs_plain"] = row["p50_ms"] / plain if varied and plain else None
    for row in results["ingestion"]:
        base = next(r for r in results["ingestion"]
                    if r["backend"] == row["backend"] and r["clients"] == 1)
        row["rate_vs_1_client"] = row["per_s"] / base["per_s"]


def tables(results: dict) -> list[Table]:
    latency = Table(title="Warm proposal latency over HTTP (ms)")
    for column in ("database", "agent", "count", "pending", "pool", "p50", "p99",
                   "p50 / random", "p50 / plain"):
        latency.add_column(column, justify="right")

    def ratio(value: float | None) -> str:
        return "" if value is None else f"{value:.2f}"

    for r in results["proposal_latency"]:
        latency.add_row(r["backend"], r["agent"], str(r["count"]), str(r["pending"]),
                        str(r["candidates"]), f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}",
                        ratio(r["p50_vs_random"]), ratio(r["p50_vs_plain"]))
    ingest = Table(title="Observation ingestion over HTTP, one observation per request")
    for column in ("database", "clients", "campaigns", "obs", "obs/s", "p50 ms", "p99 ms",
                   "rate / 1 client"):
        ingest.add_column(column, justify="right")
    for r in results["ingestion"]:
        ingest.add_row(r["backend"], str(r["clients"]), r["campaigns"], str(r["observations"]),
                       f"{r['per_s']:.0f}", f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}",
                       f"{r['rate_vs_1_client']:.2f}")
    checks = Table(title="Targets")
    for column in ("measurement", "target", "measured", "met"):
        checks.add_column(column, justify="right")
    for row in target_checks(results):
        checks.add_row(row["measurement"], row["target"], row["measured"],
                       "yes" if row["met"] else "no")
    return [latency, ingest, checks]


def target_checks(results: dict) -> list[dict]:
    rows = []
    for r in results["ingestion"]:
        if r["backend"] == "postgresql" and r["clients"] == 32:
            name = f"postgresql, 32 clients, {r['campaigns']} campaigns"
            rows.append({"measurement": f"{name}: obs/s", "target": ">= 1000",
                         "measured": f"{r['per_s']:.0f}",
                         "met": r["per_s"] >= TARGETS["ingestion_per_s_postgresql_32"]})
            rows.append({"measurement": f"{name}: p99", "target": "<= 50 ms",
                         "measured": f"{r['p99_ms']:.1f} ms",
                         "met": r["p99_ms"] <= TARGETS["ingestion_p99_ms_postgresql_32"]})
    for r in results["proposal_latency"]:
        if r["count"] == 1 and r["pending"] == r["candidates"] == 0:
            rows.append({"measurement": f"{r['backend']}, {r['agent']}: proposal p50",
                         "target": "<= 25 ms", "measured": f"{r['p50_ms']:.1f} ms",
                         "met": r["p50_ms"] <= TARGETS["proposal_p50_ms_count_1"]})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer requests per measurement")
    parser.add_argument("--json", type=Path, required=True, help="where to write the results")
    parser.add_argument("--postgres-url", default=os.environ.get("BASIL_TEST_POSTGRES_URL"),
                        help="a PostgreSQL server to create a scratch database on")
    parser.add_argument("--agents", type=lambda text: text.split(","), default=None,
                        help="comma-separated agent ids to time (default: every hosted one)")
    args = parser.parse_args()
    console = Console()
    results: dict = {"quick": args.quick, "machine": platform.node(),
                     "cpus": os.cpu_count(), "load_average_at_start": os.getloadavg(),
                     "targets": TARGETS,
                     "proposal_latency": [], "ingestion": []}
    backends: list[tuple[str, str | None]] = [("sqlite", None)]
    if args.postgres_url:
        backends.append(("postgresql", args.postgres_url))
    for backend, base_url in backends:
        if base_url is None:
            part = run_backend(backend, None, args.quick, args.agents, console)
        else:
            with scratch_postgres_database(base_url) as url:
                part = run_backend(backend, url, args.quick, args.agents, console)
        for key in ("proposal_latency", "ingestion"):
            results[key].extend(part[key])
    add_ratios(results)
    results["target_checks"] = target_checks(results)
    results["load_average_at_end"] = os.getloadavg()
    for table in tables(results):
        console.print(table)
    console.print(f"load average (1 min) at start {results['load_average_at_start'][0]:.1f}, "
                  f"at end {results['load_average_at_end'][0]:.1f}, on {os.cpu_count()} CPUs")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
