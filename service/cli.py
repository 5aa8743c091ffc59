"""The ``basil`` command line. Each group lives beside the code it drives."""

from __future__ import annotations

import typer

app = typer.Typer(help="Basil: Bayes-adaptive experiment design for self-driving labs.",
                  no_args_is_help=True, add_completion=False)
db = typer.Typer(help="Database schema (Alembic).", no_args_is_help=True)
keys = typer.Typer(help="API keys.", no_args_is_help=True)
app.add_typer(db, name="db")
app.add_typer(keys, name="keys")


def _not_yet(what: str) -> None:
    typer.echo(f"basil {what}: not implemented yet", err=True)
    raise typer.Exit(code=2)


@app.command()
def serve() -> None:
    """Start the HTTP API (SQLite under BASIL_DATA_DIR unless BASIL_DATABASE_URL is set)."""
    _not_yet("serve")


@app.command()
def train() -> None:
    """Train a shipped agent and write its checkpoint and model card."""
    _not_yet("train")


@app.command()
def bench() -> None:
    """Run campaigns of several agents on the same tasks and report regret and latency."""
    _not_yet("bench")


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
def db_upgrade() -> None:
    """Migrate the database to the newest revision."""
    _not_yet("db upgrade")


@keys.command("create")
def keys_create() -> None:
    """Create an API key."""
    _not_yet("keys create")


if __name__ == "__main__":
    app()
