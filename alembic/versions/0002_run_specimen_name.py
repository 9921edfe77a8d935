"""Runs get a short specimen name next to the free-form notes.

Revision ID: 0002
Revises: 0001
Create Date: 2025-12-12
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("specimen_name", sa.String(200), nullable=True))


def downgrade() -> None:
    # SQLite drops a column by recreating the table (batch mode), rows kept.
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("specimen_name")
