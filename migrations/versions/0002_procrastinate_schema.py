"""The procrastinate job-queue schema (PostgreSQL only; SQLite runs jobs in process).

The SQL is the schema file of the installed procrastinate (3.10); a later procrastinate
release that changes its schema needs a revision applying its migration files.

Revision ID: 0002
Revises: 0001
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    from procrastinate.schema import SchemaManager

    # The driver connection runs the multi-statement script without placeholder parsing.
    bind.connection.driver_connection.execute(SchemaManager.get_schema())


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        raise NotImplementedError("procrastinate's schema is not removed by a downgrade")
