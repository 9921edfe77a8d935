"""A run as a lab notebook: one step counter per run, and its functions and playlists.

``steps.step`` becomes the run's own sequence number (1..N in the order stored);
the worker's counter it held moves to ``steps.worker_step``. Existing steps are
numbered per run in their stored order. ``activities`` records the function
generator tests and playlists of a run, and ``steps.activity_id`` the one a
step was part of. ``runs.time_offset_s`` (0 for every run so far) keeps a run
reopened after a restart on one time axis.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "activities",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("summary", sa.Text(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=True),
        sa.Column("started_at", sa.DateTime(), nullable=False),
        sa.Column("t_start", sa.Float(), nullable=False),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
        sa.Column("t_end", sa.Float(), nullable=True),
        sa.Column("outcome", sa.String(16), nullable=True),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.CheckConstraint("kind IN ('function', 'playlist')", name="ck_activities_kind"),
        sa.CheckConstraint("outcome IN ('completed', 'cancelled', 'faulted', 'interrupted')",
                           name="ck_activities_outcome"),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name="fk_activities_run_id_runs", ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["user_id"], ["users.id"], name="fk_activities_user_id_users"),
        sa.PrimaryKeyConstraint("id", name="pk_activities"),
    )
    op.create_index("ix_activities_run_id_id", "activities", ["run_id", "id"])
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("time_offset_s", sa.Float(), nullable=False, server_default="0"))
    with op.batch_alter_table("steps") as batch:
        batch.add_column(sa.Column("worker_step", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("activity_id", sa.Integer(), nullable=True))
    # The worker's counter moves over; each run's steps are numbered 1..N in stored order.
    op.execute("UPDATE steps SET worker_step = step")
    op.execute("UPDATE steps SET step = (SELECT count(*) FROM steps AS earlier "
               "WHERE earlier.run_id = steps.run_id AND earlier.id <= steps.id)")
    with op.batch_alter_table("steps") as batch:
        batch.alter_column("worker_step", existing_type=sa.Integer(), nullable=False)
        batch.create_unique_constraint("uq_steps_run_id_step", ["run_id", "step"])
        batch.create_foreign_key("fk_steps_activity_id_activities", "activities", ["activity_id"], ["id"],
                                 ondelete="SET NULL")


def downgrade() -> None:
    # The worker's counter goes back into steps.step; the per-run numbers are dropped.
    with op.batch_alter_table("steps") as batch:
        batch.drop_constraint("fk_steps_activity_id_activities", type_="foreignkey")
        batch.drop_constraint("uq_steps_run_id_step", type_="unique")
    op.execute("UPDATE steps SET step = worker_step")
    with op.batch_alter_table("steps") as batch:
        batch.drop_column("activity_id")
        batch.drop_column("worker_step")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("time_offset_s")
    op.drop_index("ix_activities_run_id_id", table_name="activities")
    op.drop_table("activities")
