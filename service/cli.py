"""The ``basil`` command line. Each group lives beside the code it drives."""

from __future__ import annotations

import threading
from pathlib import Path

import typer

from benchmarks.harness import bench

app = typer.Typer(
    help="Basil: Bayes-adaptive experiment design for self-driving labs.",
    no_args_is_help=True,
    add_completion=False,
)
app.command("bench")(bench)
db = typer.Typer(help="Database schema (Alembic).", no_args_is_help=True)
keys = typer.Typer(help="API keys.", no_args_is_help=True)
campaign = typer.Typer(help="Campaigns, straight from the database.", no_args_is_help=True)
app.add_typer(db, name="db")
app.add_typer(keys, name="keys")
app.add_typer(campaign, name="campaign")


@app.command()
def serve(
    host: str = typer.Option(None, help="default: BASIL_HOST (127.0.0.1)"),
    port: int = typer.Option(None, help="default: BASIL_PORT (8000)"),
    workers: int = typer.Option(1, help="HTTP worker processes (PostgreSQL only)"),
) -> None:
    """Start the HTTP API (SQLite under BASIL_DATA_DIR unless BASIL_DATABASE_URL is set)."""
    import uvicorn

    from service.db import upgrade
    from service.settings import Settings

    settings = Settings()
    upgrade(settings.url)
    if workers > 1 and settings.is_sqlite:
        typer.echo("basil serve: several workers need PostgreSQL (BASIL_DATABASE_URL)", err=True)
        raise typer.Exit(code=2)
    uvicorn.run(
        "service.app:create_app",
        factory=True,
        host=host or settings.host,
        port=port or settings.port,
        workers=workers,
        timeout_worker_healthcheck=settings.worker_healthcheck_s,
        log_level=settings.log_level,
    )


@app.command()
def worker(
    concurrency: int = typer.Option(1, help="jobs run at the same time by this process"),
) -> None:
    """Run asynchronous jobs: procrastinate on PostgreSQL, a polling loop on SQLite."""
    from service.db import Database, upgrade
    from service.jobs import InProcessWorker, procrastinate_app
    from service.settings import Settings

    settings = Settings()
    upgrade(settings.url)
    if settings.uses_procrastinate:
        procrastinate_app(settings.url).run_worker(queues=["basil"], concurrency=concurrency)
        return
    runner = InProcessWorker(Database.from_url(settings.url), settings.job_poll_s)
    runner.start()
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        runner.stop()


@app.command()
def openapi(
    output: str = typer.Option("openapi.yaml", help="where to write the contract"),
) -> None:
    """Write the OpenAPI contract generated from the app (checked in as openapi.yaml)."""
    from service.openapi import write_openapi

    write_openapi(output)
    typer.echo(f"wrote {output}")


TRAINABLE = ("varibased", "varibased-bandit", "rl2", "rl2-gridworld")


@app.command()
def train(
    agent: str = typer.Option("varibased-bandit", help=f"one of {', '.join(TRAINABLE)}"),
    steps: int = typer.Option(100_000, help="environment steps (rl2, rl2-gridworld: PPO updates)"),
    seed: int = typer.Option(0, help="PRNG seed of initialisation and training tasks"),
    minutes: float = typer.Option(30.0, help="wall-clock limit"),
    particles: int = typer.Option(16, help="planner particles while acting (VariBAsED)"),
    depth: int = typer.Option(2, help="planner depth while acting (VariBAsED)"),
    eval_every: int = typer.Option(20, help="iterations between held-out evaluations (VariBAsED)"),
    eval_tasks: int = typer.Option(32, help="held-out tasks per cell and mode (VariBAsED)"),
    resume: bool = typer.Option(False, help="continue from the saved training state"),
    init_from: Path | None = typer.Option(
        None, help="start from this checkpoint's parameters (fine-tuning; VariBAsED)"
    ),
    learning_rate: float | None = typer.Option(None, help="replace the preset's (VariBAsED)"),
    decay: bool = typer.Option(
        False,
        help="cosine-decay the learning rate to a tenth (varibased: and its uniform"
        " exploration to none; rl2-gridworld: and its entropy bonus)",
    ),
    hosted_frame: bool = typer.Option(
        False, help="train in the hosted data frame of --init-from's card (varibased)"
    ),
    memory: int | None = typer.Option(
        None, help="observations the outcome decoder attends over (default: the preset's; 0: none)"
    ),
) -> None:
    """Train a shipped agent; writes its checkpoint and model card to agents/checkpoints/."""
    if agent not in TRAINABLE:
        raise typer.BadParameter(f"must be one of {list(TRAINABLE)}", param_hint="--agent")
    if agent in ("rl2", "rl2-gridworld"):
        from agents.training import gridworld, rl2

        if decay and agent == "rl2":
            raise typer.BadParameter("rl2 trains at a constant rate", param_hint="--decay")
        module = rl2 if agent == "rl2" else gridworld
        args = ["--updates", str(steps), "--seed", str(seed), "--minutes", str(minutes)]
        module.main(args + (["--decay"] if decay else []))
        return
    from agents.training.train import train as train_varibased

    path = train_varibased(
        agent=agent,
        steps=steps,
        seed=seed,
        minutes=minutes,
        particles=particles,
        depth=depth,
        eval_every=eval_every,
        eval_tasks=eval_tasks,
        resume=resume,
        init_from=init_from,
        learning_rate=learning_rate,
        decay=decay,
        hosted_frame=hosted_frame,
        memory=memory,
    )
    typer.echo(f"checkpoint written to {path}")


@app.command()
def demo(
    steps: int = typer.Option(20, help="experiments in the campaign"),
    dims: int = typer.Option(2, help="parameters of the fourier task"),
    seed: int = typer.Option(0, help="PRNG seed of task and agent"),
) -> None:
    """A short simulated campaign: random search on the fourier prior, regret per step."""
    from benchmarks.demo import run_demo

    run_demo(steps=steps, dims=dims, seed=seed)


@db.command("upgrade")
def db_upgrade(revision: str = typer.Argument("head")) -> None:
    """Migrate the database to the newest revision."""
    from service.db import upgrade
    from service.settings import Settings

    upgrade(Settings().url, revision)
    typer.echo(f"database at {revision}")


@keys.command("create")
def keys_create(
    name: str = typer.Option(..., help="who holds the key"),
    project: str = typer.Option("default", help="the only project the key sees"),
    scope: list[str] = typer.Option(["read", "propose", "observe"], help="repeatable"),
) -> None:
    """Create an API key directly in the database; prints it once."""
    from service.db import Database, upgrade
    from service.security import SCOPES, create_key
    from service.settings import Settings

    unknown = sorted(set(scope) - set(SCOPES))
    if unknown:
        typer.echo(f"unknown scope(s) {unknown}; choose from {list(SCOPES)}", err=True)
        raise typer.Exit(code=2)
    settings = Settings()
    upgrade(settings.url)
    database = Database.from_url(settings.url)
    with database.write() as session:
        _, key = create_key(session, name, project, scope)
    typer.echo(key)


@campaign.command("list")
def campaign_list() -> None:
    """Campaigns of every project."""
    from rich.console import Console
    from rich.table import Table
    from sqlalchemy import select

    from service.db import Database
    from service.models import Campaign
    from service.settings import Settings

    table = Table("id", "name", "agent", "version", "archived")
    with Database.from_url(Settings().url).read() as session:
        for c in session.scalars(select(Campaign).order_by(Campaign.created_at)):
            table.add_row(c.id, c.name, c.agent_id, str(c.version), str(c.archived))
    Console().print(table)


@campaign.command("replay")
def campaign_replay(campaign_id: str) -> None:
    """Rebuild the belief from the observation log and compare it with the snapshot."""
    from service.campaigns import replay
    from service.db import Database
    from service.settings import Settings

    report = replay(Database.from_url(Settings().url), campaign_id)
    typer.echo(
        f"campaign {report.campaign_id}: replayed {report.step} observations, snapshot at "
        f"step {report.stored_step}, max |difference| {report.max_abs_diff:.3g}: "
        + ("identical" if report.identical else "DIFFERENT")
    )
    if not report.identical:
        raise typer.Exit(code=1)


if __name__ == "__main__":
    app()
