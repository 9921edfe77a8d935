"""Hybrid simulation runs and their committed steps.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

STATUSES = "'created', 'running', 'paused', 'done', 'aborted', 'failed', 'interrupted'"


def upgrade() -> None:
    op.create_table(
        "hybrid_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("model", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("step", sa.Integer(), nullable=False),
        sa.Column("total_steps", sa.Integer(), nullable=False),
        sa.Column("dt_s", sa.Float(), nullable=False),
        sa.Column("dofs", sa.JSON(), nullable=False),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("state", sa.JSON(), nullable=True),
        sa.CheckConstraint(f"status IN ({STATUSES})", name="ck_hybrid_runs_status"),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name="fk_hybrid_runs_run_id_runs", ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["created_by"], ["users.id"], name="fk_hybrid_runs_created_by_users"),
        sa.PrimaryKeyConstraint("id", name="pk_hybrid_runs"),
    )
    op.create_table(
        "hybrid_steps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("hybrid_run_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("record", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["hybrid_run_id"], ["hybrid_runs.id"], name="fk_hybrid_steps_hybrid_run_id_hybrid_runs",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_hybrid_steps"),
        sa.UniqueConstraint("hybrid_run_id", "index", name="uq_hybrid_steps_hybrid_run_id_index"),
    )


def downgrade() -> None:
    op.drop_table("hybrid_steps")
    op.drop_table("hybrid_runs")
