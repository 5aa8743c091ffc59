"""Proposal latency and throughput under concurrent load, with and without merging, and cold
start with and without the persistent compilation cache, against a real ``basil serve``.

    python benchmarks/service_load.py --json PATH [--repeats N] [--agent gp-ei] [--particles N]
        [--postgres postgresql+psycopg://postgres@127.0.0.1:5432/test [--api-workers N]]

- Load: 1, 8 and 32 concurrent clients, each on its own campaign (a 2-D box holding ten
  observations), each sending single proposals back to back and cancelling each proposed
  experiment (so every request plans the same shape); p50/p99 of the proposal requests and
  throughput (proposals per second of wall time, cancels included). Two servers run side by
  side, ``BASIL_MERGE_PROPOSALS`` off and on; the load waits until both have warmed up
  (``basil_warm_up_running`` is 0), a warm-up round of requests precedes the measurements,
  and then ``--rounds`` rounds alternate between the two servers (who goes first alternates
  too), so a slow spell of this shared machine falls on both: each row gives the medians
  over its rounds, and their throughputs. Each row also gives, per proposal (its cancel
  included), the server process's CPU time and the planner's wall time, and the share of
  the run the planner was busy: merging can only shrink the planner's part of a proposal's cost.
- Arrivals (``--rates``): the same 32 campaigns, but as a lab sends them: each campaign's
  proposals arrive at Poisson times (open loop) at a total rate of R per second, whether or
  not earlier answers have come back. Latency counts from the scheduled arrival, so a
  request that waits for its campaign's previous one is charged the wait (no coordinated
  omission). Each rate runs ``--arrival-seconds``; both merging settings, same arrivals, one
  after the other.
- Ceiling: the same 32-client load with the ``random`` agent, whose proposals need next to
  no planning: the throughput of the HTTP and database path alone. Its ratio to the agent's
  throughput without merging bounds what merging (or any planner speed-up) can gain here.
- Cold start: time from spawning ``basil serve`` (warm-up off) to the answer of the first
  proposal on an existing campaign, once with an empty compilation cache, once with the
  cache that first run filled.
``--api-workers N`` (with ``--postgres``) runs the load and the ceiling against ``basil serve
--workers N``: the server's CPU is then that of the whole process tree, and the planner
figures (mean batch, planner time and busy share) are left out, since each process keeps
its own ``/metrics`` and a scrape reaches one of them. The wait for the warm-up reads one
process too; the processes warm up side by side, and the warm-up round of requests follows.
The servers inherit this process's environment: ``BASIL_REQUEST_THREADS=40`` runs them with
anyio's default thread count instead of the service's (the JSON records which ran).
``--particles`` gives every campaign that planning budget instead of the agent's own, so
that planning, the part merging can share, dominates a proposal's cost.
Clients and server share this machine's cores. The database is SQLite, or with
``--postgres`` a scratch database on that PostgreSQL server for the load and the ceiling
(dropped afterwards; cold start stays on SQLite, since it measures compilation).
"""

from __future__ import annotations

import argparse
import contextlib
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
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # see benchmarks/service.py

from benchmarks.server_process import ServerProcess, scratch_postgres_database  # noqa: E402
from service.client import BasilClient  # noqa: E402
from service.settings import Settings  # noqa: E402

BOX = {"parameters": [{"name": f"x{i}", "type": "continuous", "low": 0.0, "high": 1.0}
                      for i in range(2)]}
OBJECTIVE = {"name": "y", "goal": "maximize"}
CONCURRENCY = (1, 8, 32)
TARGETS = {"p99_ms_32": 150.0, "throughput_ratio_32": 2.0}
CEILING_AGENT = "random"
MERGE_SETTINGS = (False, True)
ROUNDS = 3  # load rounds per setting and client count; each row gives their medians


def _percentiles(seconds: list[float], prefix: str = "") -> dict[str, float]:
    ms = 1000.0 * np.asarray(seconds)
    return {f"{prefix}p50_ms": float(np.percentile(ms, 50)),
            f"{prefix}p99_ms": float(np.percentile(ms, 99))}


def _seeded_campaign(client: BasilClient, agent: str, seed: int,
                     particles: int | None = None) -> str:
    planner = None if particles is None else {"particles": particles}
    cid = client.create_campaign(name=f"load {seed}", agent=agent, design_space=BOX,
                                 objective=OBJECTIVE, budget=100_000, seed=seed,
                                 planner=planner)["id"]
    rng = np.random.default_rng(seed)
    results = []
    for e in client.propose(cid, 10)["experiments"]:
        x = np.array([e["parameters"]["x0"], e["parameters"]["x1"]])
        results.append({"experiment_id": e["id"],
                        "value": float(-np.sum((x - 0.3) ** 2) + 0.01 * rng.standard_normal())})
    client.observe(cid, results)
    return cid


def _process_tree_cpu_s(pid: int) -> float:
    """CPU seconds of process ``pid`` and its descendants so far (Linux ``/proc``)."""
    stats = {}
    for path in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = path.read_text().rsplit(")", 1)[1].split()
            stats[int(path.parent.name)] = (int(fields[1]), int(fields[11]) + int(fields[12]))
    tree, ticks = {pid}, 0
    for child in sorted(stats):  # children have larger pids than their parent, bar wrap-around
        if stats[child][0] in tree:
            tree.add(child)
    for member in tree:
        ticks += stats.get(member, (0, 0))[1]
    return ticks / os.sysconf("SC_CLK_TCK")


def _usage(server: ServerProcess) -> dict[str, float | None]:
    """Counters of the server so far: planner calls, experiments planned and planner wall
    seconds (its ``/metrics``; None with several API processes, see the docstring), and the
    server's CPU seconds."""
    cpu_s = _process_tree_cpu_s(server.process.pid)
    if server.api_workers > 1:
        return {"calls": None, "planned": None, "planner_s": None, "cpu_s": cpu_s}
    totals = server.metric_totals()
    return {
        "calls": totals.get("basil_planner_batch_size_count", 0.0),
        "planned": totals.get("basil_planner_batch_size_sum", 0.0),
        "planner_s": totals.get("basil_planner_duration_seconds_sum", 0.0),
        "cpu_s": cpu_s,
    }


def _usage_between(before: dict, after: dict, proposals: int, wall: float) -> dict:
    """Per proposal cycle (a proposal and its cancel): the mean merged batch, the server's
    CPU time and the planner's wall time; and the share of the run the planner was busy.
    Merging can only shrink the planner's part: these say how much there is to shrink."""
    server_cpu_ms = 1000.0 * (after["cpu_s"] - before["cpu_s"]) / proposals
    if after["calls"] is None:
        return {"mean_batch": None, "server_cpu_ms": server_cpu_ms, "planner_ms": None,
                "planner_busy": None}
    d = {k: after[k] - before[k] for k in before}
    return {"mean_batch": d["planned"] / max(d["calls"], 1.0),
            "server_cpu_ms": server_cpu_ms,
            "planner_ms": 1000.0 * d["planner_s"] / proposals,
            "planner_busy": d["planner_s"] / wall}


def _load(server: ServerProcess, campaigns: list[str], repeats: int) -> dict:
    """Every client proposes ``repeats`` times on its own campaign, all starting together;
    also the mean number of proposals per planner call (the merged batch size), and the
    latency of the cancels (a request queued for a thread may wait in either)."""
    clients = len(campaigns)
    latencies: list[list[float]] = [[] for _ in range(clients)]
    cancels: list[list[float]] = [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def robot(index: int) -> None:
        with BasilClient(server.base_url, server.admin_key, timeout=120.0) as client:
            client.get_campaign(campaigns[index])
            barrier.wait()
            for _ in range(repeats):
                start = time.perf_counter()
                experiments = client.propose(campaigns[index], 1)["experiments"]
                latencies[index].append(time.perf_counter() - start)
                start = time.perf_counter()
                client.cancel_experiment(campaigns[index], experiments[0]["id"])
                cancels[index].append(time.perf_counter() - start)

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    before = _usage(server)
    barrier.wait()
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - start
    total = clients * repeats
    return {"clients": clients, "proposals": total, "seconds": wall, "per_s": total / wall,
            **_usage_between(before, _usage(server), total, wall),
            **_percentiles([s for client_s in latencies for s in client_s]),
            **_percentiles([s for client_s in cancels for s in client_s], "cancel_")}


def arrival_times(campaigns: int, rate: float, seconds: float, seed: int) -> list[np.ndarray]:
    """Per campaign, Poisson arrival offsets (s) of a total ``rate`` per second."""
    rng = np.random.default_rng(seed)
    per_campaign = rate / campaigns
    times = []
    for _ in range(campaigns):
        gaps = rng.exponential(1.0 / per_campaign, size=int(3 * per_campaign * seconds) + 10)
        arrivals = np.cumsum(gaps)
        times.append(arrivals[arrivals < seconds])
    return times


def _arrivals(server: ServerProcess, campaigns: list[str], rate: float, seconds: float) -> dict:
    """Open-loop load at ``rate`` proposals/s over all campaigns (see the module docstring)."""
    schedule = arrival_times(len(campaigns), rate, seconds, seed=int(rate))
    latencies: list[list[float]] = [[] for _ in campaigns]
    barrier = threading.Barrier(len(campaigns) + 1)
    origin: list[float] = []

    def robot(index: int) -> None:
        with BasilClient(server.base_url, server.admin_key, timeout=120.0) as client:
            client.get_campaign(campaigns[index])
            barrier.wait()
            for offset in schedule[index]:
                due = origin[0] + offset
                time.sleep(max(0.0, due - time.perf_counter()))
                experiments = client.propose(campaigns[index], 1)["experiments"]
                latencies[index].append(time.perf_counter() - due)
                client.cancel_experiment(campaigns[index], experiments[0]["id"])

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(len(campaigns))]
    for thread in threads:
        thread.start()
    before = _usage(server)
    origin.append(time.perf_counter() + 0.2)
    barrier.wait()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - origin[0]
    total = sum(len(t) for t in schedule)
    return {"rate": rate, "proposals": total, "achieved_per_s": total / wall,
            **_usage_between(before, _usage(server), total, wall),
            **_percentiles([s for client_s in latencies for s in client_s])}


def _median_row(rounds: list[dict]) -> dict:
    """Per field, the median over the rounds of one setting (None stays None); the rounds'
    throughputs are kept too."""
    row = {}
    for key, value in rounds[0].items():
        values = [r[key] for r in rounds]
        same = value is None or all(v == value for v in values)
        row[key] = value if same else float(np.median(values))
    return {**row, "rounds_per_s": [r["per_s"] for r in rounds]}


def load_runs(root: Path, agent: str, repeats: int, rates: list[float], arrival_seconds: float,
              console: Console, particles: int | None = None,
              database_url: str | None = None,
              api_workers: int = 1, rounds: int = ROUNDS) -> tuple[list[dict], list[dict]]:
    """Both servers (merging off and on) run side by side, and the load alternates between
    them round by round, so that a slow spell of this shared machine falls on both."""
    rows, arrival_rows = [], []
    with contextlib.ExitStack() as stack:
        servers = {}
        for merge in MERGE_SETTINGS:
            env = {"BASIL_MERGE_PROPOSALS": str(merge).lower(), "BASIL_WARM_UP": "true"}
            servers[merge] = stack.enter_context(ServerProcess(
                root / f"load-merge-{merge}", database_url, env=env, api_workers=api_workers))
        campaigns = {}
        for merge, server in servers.items():
            console.log(f"merge={merge}: warm-up took {server.wait_for_warm_up():.1f} s more")
            with BasilClient(server.base_url, server.admin_key, timeout=120.0) as admin:
                # On PostgreSQL the two share the database: the first one's campaigns serve.
                existing = [c["id"] for c in admin.iter_campaigns()]
                campaigns[merge] = existing or [_seeded_campaign(admin, agent, s, particles)
                                                for s in range(max(CONCURRENCY))]
        for clients in CONCURRENCY:
            for merge, server in servers.items():
                _load(server, campaigns[merge][:clients], 3)  # warm-up: compiles this batch
            measured: dict[bool, list[dict]] = {merge: [] for merge in servers}
            for index in range(rounds):
                for merge in MERGE_SETTINGS[::(-1) ** index]:  # alternate who goes first
                    measured[merge].append(
                        _load(servers[merge], campaigns[merge][:clients], repeats))
            for merge in MERGE_SETTINGS:
                row = {"merge": merge, **_median_row(measured[merge])}
                console.log(row)
                rows.append(row)
        for index, rate in enumerate(rates):
            for merge in MERGE_SETTINGS[::(-1) ** index]:
                row = {"merge": merge, **_arrivals(servers[merge], campaigns[merge], rate,
                                                   arrival_seconds)}
                console.log(row)
                arrival_rows.append(row)
    arrival_rows.sort(key=lambda r: (r["merge"], r["rate"]))
    return rows, arrival_rows


def ceiling_run(root: Path, repeats: int, console: Console,
                database_url: str | None = None, api_workers: int = 1) -> dict:
    """The closed-loop load at the most clients with ``CEILING_AGENT`` (see the docstring)."""
    env = {"BASIL_WARM_UP": "false"}
    with ServerProcess(root / "ceiling", database_url, env=env,
                       api_workers=api_workers) as server:
        with BasilClient(server.base_url, server.admin_key, timeout=120.0) as admin:
            campaigns = [_seeded_campaign(admin, CEILING_AGENT, s)
                         for s in range(max(CONCURRENCY))]
        _load(server, campaigns, 3)
        row = {"agent": CEILING_AGENT, **_load(server, campaigns, repeats)}
    console.log(row)
    return row


def _first_proposal_s(data_dir: Path, cache_dir: Path, campaign: str | None, agent: str):
    env = {"BASIL_WARM_UP": "false", "BASIL_COMPILATION_CACHE_DIR": str(cache_dir)}
    server = ServerProcess(data_dir, env=env)
    start = time.perf_counter()
    with server, BasilClient(server.base_url, server.admin_key, timeout=300.0) as client:
        if campaign is None:  # the setup run: make the campaign
            return _seeded_campaign(client, agent, 0), 0.0
        client.propose(campaign, 1)
        return campaign, time.perf_counter() - start


def cold_start(root: Path, agent: str) -> dict:
    data_dir = root / "cold"
    campaign, _ = _first_proposal_s(data_dir, root / "setup-cache", None, agent)
    cache = root / "cold-cache"
    _, without = _first_proposal_s(data_dir, cache, campaign, agent)
    entries = len(list(cache.iterdir()))
    _, with_cache = _first_proposal_s(data_dir, cache, campaign, agent)
    return {"without_cache_s": without, "with_cache_s": with_cache, "cache_entries": entries,
            "ratio_without_over_with": without / with_cache}


def _shown(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def summarise(rows: list[dict]) -> dict:
    by = {(r["merge"], r["clients"]): r for r in rows}
    return {
        f"throughput_ratio_{c}": by[(True, c)]["per_s"] / by[(False, c)]["per_s"]
        for c in CONCURRENCY
    } | {f"p99_ratio_{c}": by[(True, c)]["p99_ms"] / by[(False, c)]["p99_ms"]
         for c in CONCURRENCY}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=10, help="proposals per client")
    parser.add_argument("--rounds", type=int, default=ROUNDS,
                        help="alternating load rounds per setting (medians reported)")
    parser.add_argument("--agent", default="gp-ei")
    parser.add_argument("--rates", default="8,16,32",
                        help="open-loop total arrival rates, proposals/s ('' for none)")
    parser.add_argument("--arrival-seconds", type=float, default=20.0)
    parser.add_argument("--postgres", default=None, metavar="URL",
                        help="run the load on a scratch database of this PostgreSQL server")
    parser.add_argument("--particles", type=int, default=None,
                        help="the campaigns' planning budget (default: the agent's own); a "
                        "larger one makes planning, the part merging shares, dominate")
    parser.add_argument("--api-workers", type=int, default=1,
                        help="API processes of the server under load (more than 1 needs "
                        "--postgres)")
    args = parser.parse_args()
    if args.api_workers > 1 and not args.postgres:
        parser.error("--api-workers above 1 needs --postgres (SQLite takes one API process)")
    rates = [float(r) for r in args.rates.split(",") if r]
    console = Console()
    load_before = os.getloadavg()
    scratch = (scratch_postgres_database(args.postgres) if args.postgres
               else contextlib.nullcontext())
    with tempfile.TemporaryDirectory(prefix="basil-load-") as tmp, scratch as database_url:
        root = Path(tmp)
        rows, arrival_rows = load_runs(root, args.agent, args.repeats, rates,
                                       args.arrival_seconds, console, args.particles,
                                       database_url, args.api_workers, args.rounds)
        ceiling = ceiling_run(root, args.repeats, console, database_url, args.api_workers)
        cold = cold_start(root, args.agent)
    ratios = summarise(rows)
    alone_32 = next(r for r in rows if not r["merge"] and r["clients"] == max(CONCURRENCY))
    ratios["ceiling_ratio_32"] = ceiling["per_s"] / alone_32["per_s"]
    merged_32 = next(r for r in rows if r["merge"] and r["clients"] == 32)
    checks = {
        "p99_ms_32": {"value": merged_32["p99_ms"], "target": TARGETS["p99_ms_32"],
                      "met": merged_32["p99_ms"] <= TARGETS["p99_ms_32"]},
        "throughput_ratio_32": {"value": ratios["throughput_ratio_32"],
                                "target": TARGETS["throughput_ratio_32"],
                                "met": ratios["throughput_ratio_32"]
                                >= TARGETS["throughput_ratio_32"]},
    }
    result = {"agent": args.agent, "particles": args.particles, "repeats": args.repeats,
              "api_workers": args.api_workers,
              "request_threads": Settings().request_threads,
              "database": "postgresql" if args.postgres else "sqlite", "load": rows,
              "arrivals": arrival_rows, "ceiling": ceiling, "ratios": ratios,
              "cold_start": cold, "targets": checks, "machine": platform.platform(),
              "cpus": os.cpu_count(), "load_average_before": load_before,
              "load_average_after": os.getloadavg()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))

    budget = f", {args.particles} particles" if args.particles else ""
    processes = f", {args.api_workers} API processes" if args.api_workers > 1 else ""
    table = Table(title=f"proposal load, {args.agent}{budget}, {result['database']}{processes}, "
                  "single proposals, own campaign each")
    for column in ("merge", "clients", "p50 ms", "p99 ms", "cancel p99 ms", "proposals/s",
                   "mean batch", "server CPU ms", "planner ms", "planner busy"):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(str(r["merge"]), str(r["clients"]), f"{r['p50_ms']:.1f}",
                      f"{r['p99_ms']:.1f}", f"{r['cancel_p99_ms']:.1f}", f"{r['per_s']:.1f}",
                      _shown(r["mean_batch"], ".1f"),
                      f"{r['server_cpu_ms']:.1f}", _shown(r["planner_ms"], ".1f"),
                      _shown(r["planner_busy"], ".0%"))
    console.print(table)
    if arrival_rows:
        arrivals = Table(title=f"open-loop Poisson arrivals over {max(CONCURRENCY)} campaigns, "
                         f"{args.arrival_seconds:.0f} s per rate")
        for column in ("merge", "rate /s", "achieved /s", "p50 ms", "p99 ms", "mean batch"):
            arrivals.add_column(column, justify="right")
        for r in arrival_rows:
            arrivals.add_row(str(r["merge"]), f"{r['rate']:.0f}", f"{r['achieved_per_s']:.1f}",
                             f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}",
                             _shown(r["mean_batch"], ".1f"))
        console.print(arrivals)
    ratio_table = Table(title="merging / no merging (same run)")
    for column in ("clients", "throughput ratio", "p99 ratio"):
        ratio_table.add_column(column, justify="right")
    for c in CONCURRENCY:
        ratio_table.add_row(str(c), f"{ratios[f'throughput_ratio_{c}']:.2f}",
                            f"{ratios[f'p99_ratio_{c}']:.2f}")
    console.print(ratio_table)
    console.print(f"ceiling: {CEILING_AGENT} agent, {max(CONCURRENCY)} clients, "
                  f"{ceiling['per_s']:.1f} proposals/s (server CPU {ceiling['server_cpu_ms']:.1f} "
                  f"ms per proposal): {ratios['ceiling_ratio_32']:.2f} x {args.agent} without "
                  "merging, the most merging can gain through this HTTP and database path")
    console.print(f"cold start to first proposal: {cold['without_cache_s']:.1f} s without cache, "
                  f"{cold['with_cache_s']:.1f} s with ({cold['cache_entries']} entries), "
                  f"ratio {cold['ratio_without_over_with']:.2f}")
    for name, check in checks.items():
        console.print(f"{name}: {check['value']:.2f} (target {check['target']}) "
                      f"{'met' if check['met'] else 'NOT met'}")
    console.print(f"load average before {load_before}, after {result['load_average_after']}")


if __name__ == "__main__":
    main()
