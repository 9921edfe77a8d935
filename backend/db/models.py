"""The ORM models: users and sessions, configurations, runs, their activities, steps, samples, audit log.

The schema is created and changed only by the Alembic revisions in ``alembic/``
(``tests/backend/test_migrations.py`` checks that the head revision equals these
models). Timestamps are timezone-aware UTC :class:`~datetime.datetime` values;
SQLite keeps them as naive UTC text (:class:`UtcDateTime`). JSON columns hold
plain JSON values (SQLite stores them as text).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (JSON, Boolean, CheckConstraint, DateTime, Float, ForeignKey, Index, Integer,
                        LargeBinary, MetaData, String, Text, UniqueConstraint)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

ROLES = ("viewer", "operator", "admin")
EXIT_STATUSES = ("success", "aborted", "failed", "interrupted")
STEP_KINDS = ("step", "mixed-step", "stiffness-probe")
ACTIVITY_KINDS = ("function", "playlist")
ACTIVITY_OUTCOMES = ("completed", "cancelled", "faulted", "interrupted")
# The boxes of a station (``control_worker.station.config``): a one-box setup is box "A".
STATION_BOXES = ("A", "B", "C")
# The station a lone server is (``Settings.station_name``); servers sharing a lab's database name
# themselves, and each reads and writes its own runs, hybrid runs, events, invitations and lease.
LONE_STATION = "local"
STATION_NAME_LENGTH = 64

# Deterministic constraint names, so that migrations (and SQLite's batch mode,
# which recreates tables) can refer to them.
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(UTC)


class UtcDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime stored as a naive UTC ``DATETIME``.

    Naive datetimes are refused on the way in (their zone is unknown); values
    come back with ``tzinfo=UTC``.
    """

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime: pass a timezone-aware value")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


def _quoted(values: tuple[str, ...]) -> str:
    return ", ".join(f"'{v}'" for v in values)


def check_box(box: str) -> str:
    """``box`` if it names a station's box (:data:`STATION_BOXES`); ValueError otherwise."""
    if box not in STATION_BOXES:
        raise ValueError(f"box {box!r}: expected one of {', '.join(STATION_BOXES)}")
    return box


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UtcDateTime, dict[str, Any]: JSON, list[Any]: JSON}


class User(Base):
    """An account; ``role`` is one of :data:`ROLES`. Users are disabled, not deleted."""

    __tablename__ = "users"
    __table_args__ = (CheckConstraint(f"role IN ({_quoted(ROLES)})", name="role"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(32), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    role: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    disabled: Mapped[bool] = mapped_column(Boolean, default=False)


class LoginSession(Base):
    """A login: only the SHA-256 (hex) of the random bearer token is stored."""

    __tablename__ = "login_sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]
    last_seen: Mapped[datetime] = mapped_column(default=utcnow)


class Configuration(Base):
    """One version of a named configuration document (validated before saving)."""

    __tablename__ = "configurations"
    __table_args__ = (UniqueConstraint("name", "version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    version: Mapped[int] = mapped_column(Integer)
    document: Mapped[dict[str, Any]]
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    comment: Mapped[str] = mapped_column(Text, default="")


class Run(Base):
    """A test run; ``exit_status`` stays NULL while the run is open.

    ``time_offset_s`` is added to the controller's clock in what the run stores (its
    steps' ``time_s``, its samples' times, its activities' windows): 0 until the run is
    reopened after a restart, whose new worker's clock starts again at 0, then what
    keeps the run on one time axis (:func:`backend.services.runs.reopen_run`).
    """

    __tablename__ = "runs"
    __table_args__ = (CheckConstraint(f"exit_status IN ({_quoted(EXIT_STATUSES)})", name="exit_status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    configuration: Mapped[dict[str, Any]]
    configuration_id: Mapped[int | None] = mapped_column(
        ForeignKey("configurations.id", ondelete="SET NULL"))
    operator_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    specimen_name: Mapped[str | None] = mapped_column(String(200))
    specimen_notes: Mapped[str] = mapped_column(Text, default="")
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    stopped_at: Mapped[datetime | None]
    exit_status: Mapped[str | None] = mapped_column(String(16))
    reason: Mapped[str | None] = mapped_column(Text)
    time_offset_s: Mapped[float] = mapped_column(Float, default=0.0)
    station: Mapped[str] = mapped_column(String(STATION_NAME_LENGTH), default=LONE_STATION,
                                         server_default=LONE_STATION, index=True)


class Activity(Base):
    """A function-generator test or a playlist (``kind``: :data:`ACTIVITY_KINDS`) in a run.

    ``params`` are the command's, as sent (SI); ``summary`` says them in lab units.
    ``t_start`` and ``t_end`` are the controller's clock (s, the time base of the
    steps' ``time_s`` and the sample archive): the continuous data window it
    covers. ``outcome`` (:data:`ACTIVITY_OUTCOMES`) and ``t_end`` stay NULL while
    it runs; ``reason`` says why it was cancelled or faulted.
    """

    __tablename__ = "activities"
    __table_args__ = (CheckConstraint(f"kind IN ({_quoted(ACTIVITY_KINDS)})", name="kind"),
                      CheckConstraint(f"outcome IN ({_quoted(ACTIVITY_OUTCOMES)})", name="outcome"),
                      Index("ix_activities_run_id_id", "run_id", "id"))

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    params: Mapped[dict[str, Any]]
    summary: Mapped[str] = mapped_column(Text)
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    t_start: Mapped[float] = mapped_column(Float)
    ended_at: Mapped[datetime | None]
    t_end: Mapped[float | None] = mapped_column(Float)
    outcome: Mapped[str | None] = mapped_column(String(16))
    reason: Mapped[str | None] = mapped_column(Text)


class Step(Base):
    """A completed step from the worker's journal (SI units: m, rad, N, N·m, s).

    ``record`` is the whole journal record; the other columns are extracted
    from it. ``journal_seq`` is unique, so a redelivered record is stored once.
    ``step`` numbers the run's steps 1..N in the order stored; ``worker_step`` is
    the worker's own counter in the record (global, or a mixed plan's own), kept
    for tracing a step back to the worker's log. ``activity_id`` is the function
    or playlist the step was part of. ``strokes``, ``forces`` and ``commands``
    (actuator space) are NULL for mixed-mode steps, whose records carry only the
    Cartesian quantities.

    ``box`` is the station's box (:data:`STATION_BOXES`) whose worker journaled
    the step; each box has its own journal, so ``journal_seq`` is unique per
    box of a station (``station``, its run's), and its own numbers in the run
    (``step`` 1..N per run and box).
    ``station_step`` is the station step the record belongs to: the records of
    the boxes of one station step share it (NULL for a step sent to one box).
    """

    __tablename__ = "steps"
    __table_args__ = (CheckConstraint(f"box IN ({_quoted(STATION_BOXES)})", name="box"),
                      Index("ix_steps_run_id_id", "run_id", "id"),
                      Index("ix_steps_run_id_box_id", "run_id", "box", "id"),
                      UniqueConstraint("station", "box", "journal_seq"), UniqueConstraint("run_id", "box", "step"))

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    box: Mapped[str] = mapped_column(String(1), server_default="A")
    station: Mapped[str] = mapped_column(String(STATION_NAME_LENGTH), default=LONE_STATION,
                                         server_default=LONE_STATION)
    journal_seq: Mapped[int] = mapped_column(Integer)
    station_step: Mapped[int | None] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer)
    worker_step: Mapped[int] = mapped_column(Integer)
    activity_id: Mapped[int | None] = mapped_column(ForeignKey("activities.id", ondelete="SET NULL"))
    substep: Mapped[int] = mapped_column(Integer, default=0)
    iteration: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(16))
    time_s: Mapped[float] = mapped_column(Float)
    target: Mapped[list[Any]]
    command: Mapped[list[Any]]
    measured_cartesian: Mapped[list[Any]]
    loads: Mapped[list[Any]]
    strokes: Mapped[list[Any] | None]
    forces: Mapped[list[Any] | None]
    commands: Mapped[list[Any] | None]
    jacobian: Mapped[list[Any] | None]
    converged: Mapped[bool] = mapped_column(Boolean)
    record: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class SampleChunk(Base):
    """A block of archived samples, rows of ``columns`` packed in ``data``.

    ``data`` is the row-major array of shape ``(count, len(columns))`` in
    ``dtype`` (``"<f4"`` or ``"<f8"``, little-endian), zlib-compressed when
    ``compression`` is ``"zlib"`` (``"none"`` otherwise). ``columns[0]`` is
    ``"time"``, stored as the offset from ``t_start`` in s so that float32
    keeps µs resolution in any run; see :mod:`backend.services.samples`.
    ``box`` is the station's box (:data:`STATION_BOXES`) whose ring the samples
    came from.
    """

    __tablename__ = "sample_chunks"
    __table_args__ = (CheckConstraint(f"box IN ({_quoted(STATION_BOXES)})", name="box"),
                      Index("ix_sample_chunks_run_id_box_t_start", "run_id", "box", "t_start"))

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    box: Mapped[str] = mapped_column(String(1), server_default="A")
    t_start: Mapped[float] = mapped_column(Float)
    t_end: Mapped[float] = mapped_column(Float)
    count: Mapped[int] = mapped_column(Integer)
    columns: Mapped[list[Any]]
    dtype: Mapped[str] = mapped_column(String(4))
    compression: Mapped[str] = mapped_column(String(8))
    data: Mapped[bytes] = mapped_column(LargeBinary)


class Event(Base):
    """The audit log: limit trips, mode changes, logins, setting changes, commands, ..."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(primary_key=True)
    time: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    kind: Mapped[str] = mapped_column(String(32))
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="SET NULL"))
    message: Mapped[str] = mapped_column(Text)
    data: Mapped[dict[str, Any] | None]
    station: Mapped[str] = mapped_column(String(STATION_NAME_LENGTH), default=LONE_STATION,
                                         server_default=LONE_STATION, index=True)


class ControlLease(Base):
    """Who holds exclusive control of a station's boxes: at most one row per station."""

    __tablename__ = "control_lease"

    id: Mapped[int] = mapped_column(primary_key=True)
    holder_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"))
    since: Mapped[datetime] = mapped_column(default=utcnow)
    station: Mapped[str] = mapped_column(String(STATION_NAME_LENGTH), default=LONE_STATION,
                                         server_default=LONE_STATION, unique=True)


HYBRID_STATUSES = ("created", "running", "paused", "done", "aborted", "failed", "interrupted", "halted")


class HybridRun(Base):
    """A hybrid simulation: its model document, where it is, and what resume needs.

    ``state`` is the coordinator's state after the last committed step
    (``HybridSimulation.state()``), written in the same transaction as that
    step's :class:`HybridStep`, so that a run resumes from exactly the steps stored.
    ``run_id`` is the test run that was open when it started (its worker steps
    are journaled there), if any.
    """

    __tablename__ = "hybrid_runs"
    __table_args__ = (CheckConstraint(f"status IN ({_quoted(HYBRID_STATUSES)})", name="status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="SET NULL"))
    name: Mapped[str] = mapped_column(String(200))
    model: Mapped[dict[str, Any]]
    status: Mapped[str] = mapped_column(String(16), default="created")
    step: Mapped[int] = mapped_column(Integer, default=0)
    total_steps: Mapped[int] = mapped_column(Integer)
    dt_s: Mapped[float] = mapped_column(Float)
    dofs: Mapped[list[Any]]
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    ended_at: Mapped[datetime | None]
    error: Mapped[str | None] = mapped_column(Text)
    state: Mapped[dict[str, Any] | None]
    station: Mapped[str] = mapped_column(String(STATION_NAME_LENGTH), default=LONE_STATION,
                                         server_default=LONE_STATION, index=True)


class HybridStep(Base):
    """One committed step of a hybrid run: ``record`` is its ``StepRecord.to_dict()``."""

    __tablename__ = "hybrid_steps"
    __table_args__ = (UniqueConstraint("hybrid_run_id", "index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    hybrid_run_id: Mapped[int] = mapped_column(ForeignKey("hybrid_runs.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column(Integer)
    record: Mapped[dict[str, Any]]


class Invitation(Base):
    """A viewer invitation: a link that opens viewer sessions until ``expires_at``
    or a revocation, optionally only while one run is open; only the SHA-256 (hex) of its
    token is stored. ``uses`` counts the sessions it opened."""

    __tablename__ = "invitations"
    __table_args__ = (CheckConstraint("role = 'viewer'", name="role"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    label: Mapped[str] = mapped_column(String(100))
    role: Mapped[str] = mapped_column(String(16), default="viewer")
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]
    uses: Mapped[int] = mapped_column(Integer, default=0)
    last_used_at: Mapped[datetime | None]
    station: Mapped[str] = mapped_column(String(STATION_NAME_LENGTH), default=LONE_STATION,
                                         server_default=LONE_STATION, index=True)


class InvitationSession(Base):
    """A viewer session opened through an invitation (no user account behind it)."""

    __tablename__ = "invitation_sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    invitation_id: Mapped[int] = mapped_column(ForeignKey("invitations.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]
    last_seen: Mapped[datetime] = mapped_column(default=utcnow)
    address: Mapped[str | None] = mapped_column(String(64))
