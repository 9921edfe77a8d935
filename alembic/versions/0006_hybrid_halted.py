"""Hybrid runs may be halted: a site failed a step, and the run resumes once the cause is fixed.

The status check of ``hybrid_runs`` gains ``halted``. Going down, halted runs become
``failed`` (what they were before the status existed).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BEFORE = "'created', 'running', 'paused', 'done', 'aborted', 'failed', 'interrupted'"
AFTER = BEFORE + ", 'halted'"
CHECK_NAME = "ck_hybrid_runs_ck_hybrid_runs_status"


def _status_check(statuses: str) -> None:
    # The name 0003 gave it (its name went through the naming convention once more), kept
    # as it is with op.f.
    with op.batch_alter_table("hybrid_runs") as batch:
        batch.drop_constraint(op.f(CHECK_NAME), type_="check")
        batch.create_check_constraint(op.f(CHECK_NAME), f"status IN ({statuses})")


def upgrade() -> None:
    _status_check(AFTER)


def downgrade() -> None:
    op.execute("UPDATE hybrid_runs SET status = 'failed' WHERE status = 'halted'")
    _status_check(BEFORE)
