"""Idempotency keys are taken in the transaction of the request's own writes, so a record
always holds a response and needs no lease: drop ``owner`` and ``lease_until`` and make the
response required. Records still leased (requests in flight, or left by a process that died)
are deleted: under the new rule their keys were never taken.

Revision ID: 0003
Revises: 0002
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.execute("DELETE FROM idempotency_records WHERE response_status IS NULL")
    with op.batch_alter_table("idempotency_records") as batch:
        batch.drop_column("owner")
        batch.drop_column("lease_until")
        batch.alter_column("response_status", existing_type=sa.Integer(), nullable=False)
        batch.alter_column("response_body", existing_type=sa.JSON(), nullable=False)


def downgrade() -> None:
    with op.batch_alter_table("idempotency_records") as batch:
        batch.alter_column("response_body", existing_type=sa.JSON(), nullable=True)
        batch.alter_column("response_status", existing_type=sa.Integer(), nullable=True)
        batch.add_column(sa.Column("lease_until", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(
            sa.Column("owner", sa.String(length=36), nullable=False, server_default="")
        )
