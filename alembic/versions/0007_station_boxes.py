"""A station of several boxes: steps and sample chunks name their box.

``steps.box`` and ``sample_chunks.box`` (``'A'``, ``'B'`` or ``'C'``; every row so far
is box A, a one-box setup's name) and ``steps.station_step``, the station step a box's
record belongs to (NULL so far). Each box has its own journal, so a journal seq is
unique per box, and each box its own step numbers in a run. The indices follow the
per-box queries (a run's steps of one box in stored order, a box's chunks in time).

Going down needs every row to be box A, the only box the older schema knows: a
database holding another box's steps or samples is refused (nothing changes) rather
than losing them; ``station_step`` is dropped (each record keeps it as journaled).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | Sequence[str] | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BOX_CHECK = "box IN ('A', 'B', 'C')"


def upgrade() -> None:
    with op.batch_alter_table("steps") as batch:
        batch.add_column(sa.Column("box", sa.String(1), nullable=False, server_default="A"))
        batch.add_column(sa.Column("station_step", sa.Integer(), nullable=True))
        batch.create_check_constraint(op.f("ck_steps_box"), BOX_CHECK)
        batch.drop_constraint("uq_steps_journal_seq", type_="unique")
        batch.drop_constraint("uq_steps_run_id_step", type_="unique")
        batch.create_unique_constraint("uq_steps_box_journal_seq", ["box", "journal_seq"])
        batch.create_unique_constraint("uq_steps_run_id_box_step", ["run_id", "box", "step"])
    op.create_index("ix_steps_run_id_box_id", "steps", ["run_id", "box", "id"])
    with op.batch_alter_table("sample_chunks") as batch:
        batch.add_column(sa.Column("box", sa.String(1), nullable=False, server_default="A"))
        batch.create_check_constraint(op.f("ck_sample_chunks_box"), BOX_CHECK)
    op.drop_index("ix_sample_chunks_run_id_t_start", table_name="sample_chunks")
    op.create_index("ix_sample_chunks_run_id_box_t_start", "sample_chunks", ["run_id", "box", "t_start"])


def _refuse_other_boxes() -> None:
    """Raise, before anything changes, if a step or a sample chunk is not box A's."""
    connection = op.get_bind()
    held = {table: connection.execute(sa.text(f"SELECT count(*) FROM {table} WHERE box != 'A'")).scalar()
            for table in ("steps", "sample_chunks")}
    if any(held.values()):
        raise RuntimeError(
            f"cannot go below revision 0007: {held['steps']} steps and {held['sample_chunks']} sample chunks "
            "belong to box B or C, which the older schema cannot hold; export those runs and delete them first")


def downgrade() -> None:
    _refuse_other_boxes()
    op.drop_index("ix_sample_chunks_run_id_box_t_start", table_name="sample_chunks")
    op.create_index("ix_sample_chunks_run_id_t_start", "sample_chunks", ["run_id", "t_start"])
    with op.batch_alter_table("sample_chunks") as batch:
        batch.drop_constraint(op.f("ck_sample_chunks_box"), type_="check")
        batch.drop_column("box")
    op.drop_index("ix_steps_run_id_box_id", table_name="steps")
    with op.batch_alter_table("steps") as batch:
        batch.drop_constraint("uq_steps_run_id_box_step", type_="unique")
        batch.drop_constraint("uq_steps_box_journal_seq", type_="unique")
        batch.drop_constraint(op.f("ck_steps_box"), type_="check")
        batch.create_unique_constraint("uq_steps_journal_seq", ["journal_seq"])
        batch.create_unique_constraint("uq_steps_run_id_step", ["run_id", "step"])
        batch.drop_column("station_step")
        batch.drop_column("box")
