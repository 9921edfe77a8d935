"""A lab's database shared by several stations: what a station owns names it.

``runs``, ``hybrid_runs``, ``events`` and ``invitations`` get ``station`` (the
server's ``--station``; every row so far is ``'local'``, a lone station's name),
indexed for the archive's filter. The control lease, one row so far, becomes one
per station: the single-row check goes, ``station`` is unique. Each station's
boxes keep their own journals: a step's journal seq is unique per station and box
(``steps.station``, its run's).

Going down needs every row to be the lone station's: a database holding another
station's runs, events, invitations or lease is refused (nothing changes).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-25
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | Sequence[str] | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

LONE_STATION = "local"
OWNED = ("runs", "hybrid_runs", "events", "invitations")
# The name 0001 gave the single-row check (the naming convention applied to a full name).
CHECK_NAME = "ck_control_lease_ck_control_lease_single_row"


def _station() -> sa.Column:
    return sa.Column("station", sa.String(64), nullable=False, server_default=LONE_STATION)


def upgrade() -> None:
    for table in OWNED:
        with op.batch_alter_table(table) as batch:
            batch.add_column(_station())
        op.create_index(f"ix_{table}_station", table, ["station"])
    with op.batch_alter_table("control_lease") as batch:
        batch.add_column(_station())
        batch.drop_constraint(op.f(CHECK_NAME), type_="check")
        batch.create_unique_constraint(op.f("uq_control_lease_station"), ["station"])
    with op.batch_alter_table("steps") as batch:
        batch.add_column(_station())
        batch.drop_constraint("uq_steps_box_journal_seq", type_="unique")
        batch.create_unique_constraint("uq_steps_station_box_journal_seq", ["station", "box", "journal_seq"])


def _refuse_other_stations() -> None:
    """Raise, before anything changes, if a row belongs to a station other than the lone one."""
    connection = op.get_bind()
    held = {table: connection.execute(sa.text(f"SELECT count(*) FROM {table} WHERE station != :lone"),
                                      {"lone": LONE_STATION}).scalar()
            for table in (*OWNED, "control_lease", "steps")}
    if any(held.values()):
        listed = ", ".join(f"{count} {table}" for table, count in held.items() if count)
        raise RuntimeError(f"cannot go below revision 0008: {listed} rows belong to stations other than "
                           f"{LONE_STATION!r}, which the older schema cannot tell apart; export and delete them first")


def downgrade() -> None:
    _refuse_other_stations()
    op.execute("UPDATE control_lease SET id = 1")       # the lone station's lease, the single row again
    with op.batch_alter_table("steps") as batch:
        batch.drop_constraint("uq_steps_station_box_journal_seq", type_="unique")
        batch.create_unique_constraint("uq_steps_box_journal_seq", ["box", "journal_seq"])
        batch.drop_column("station")
    with op.batch_alter_table("control_lease") as batch:
        batch.drop_constraint(op.f("uq_control_lease_station"), type_="unique")
        batch.create_check_constraint(op.f(CHECK_NAME), "id = 1")
        batch.drop_column("station")
    for table in reversed(OWNED):
        op.drop_index(f"ix_{table}_station", table_name=table)
        with op.batch_alter_table(table) as batch:
            batch.drop_column("station")
