"""Request and response bodies (a schema family per entity), and the bounds of every input.

Every string and list a request can carry has a maximum length, every integer
a range SQLite can store (|n| < 2^63), every number is finite: an input
outside them is a 422 before any route runs. Free-form JSON (worker command
parameters, configuration documents) is checked the same way by
:data:`JsonObject`.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import Query
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints

from backend.db.models import STATION_NAME_LENGTH
from backend.services.configurations import MAX_NAME_LENGTH as MAX_CONFIGURATION_NAME_LENGTH
from backend.services.control import MAX_REASON_LENGTH
from backend.services.runs import MAX_SPECIMEN_NAME_LENGTH
from backend.services.users import MAX_PASSWORD_LENGTH

MAX_ID = 2**63 - 1               # SQLite's largest INTEGER: ids, versions, offsets
MAX_LIST_ITEMS = 10_000          # items of one list (a playlist's targets) or keys of one object
MAX_TEXT_LENGTH = 10_000         # characters of notes, comments, reasons, strings in JSON documents
MAX_USERNAME_LENGTH = 64         # above the 32 a username may have: the service says what is wrong
MAX_KEY_LENGTH = 200             # characters of a key in a JSON document
MAX_JSON_DEPTH = 16              # nesting of a JSON document (a configuration is 4 deep)

Id = Annotated[int, Field(ge=0, le=MAX_ID)]
Version = Annotated[int, Field(ge=1, le=MAX_ID)]
Text = Annotated[str, Field(max_length=MAX_TEXT_LENGTH)]
Password = Annotated[str, Field(max_length=MAX_PASSWORD_LENGTH)]
Username = Annotated[str, Field(max_length=MAX_USERNAME_LENGTH)]
ConfigurationName = Annotated[str, Field(max_length=MAX_CONFIGURATION_NAME_LENGTH)]


def check_json(value: Any, depth: int = 0) -> None:
    """Raise ValueError unless ``value`` is JSON within the bounds above (finite, short, shallow)."""
    if depth > MAX_JSON_DEPTH:
        raise ValueError(f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
    if isinstance(value, bool) or value is None:
        return
    if isinstance(value, int):
        if abs(value) > MAX_ID:
            raise ValueError("an integer beyond ±(2^63 - 1)")
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError("numbers must be finite (no NaN or Infinity)")
    elif isinstance(value, str):
        if len(value) > MAX_TEXT_LENGTH:
            raise ValueError(f"a string longer than {MAX_TEXT_LENGTH} characters")
    elif isinstance(value, list):
        if len(value) > MAX_LIST_ITEMS:
            raise ValueError(f"a list of more than {MAX_LIST_ITEMS} items")
        for item in value:
            check_json(item, depth + 1)
    elif isinstance(value, dict):
        if len(value) > MAX_LIST_ITEMS:
            raise ValueError(f"an object of more than {MAX_LIST_ITEMS} keys")
        for key, item in value.items():
            if len(key) > MAX_KEY_LENGTH:
                raise ValueError(f"a key longer than {MAX_KEY_LENGTH} characters")
            check_json(item, depth + 1)


def _bounded_json(value: dict[str, Any]) -> dict[str, Any]:
    check_json(value)
    return value


JsonObject = Annotated[dict[str, Any], AfterValidator(_bounded_json)]
"""A JSON object with finite numbers, bounded integers, lists, strings and nesting."""


class _Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class UserPublic(_Public):
    id: int
    username: str
    role: str
    disabled: bool
    created_at: datetime


class UserCreate(BaseModel):
    username: Username
    password: Password
    role: Literal["viewer", "operator", "admin"] = "viewer"


class UserUpdate(BaseModel):
    password: Password | None = None
    role: Literal["viewer", "operator", "admin"] | None = None
    disabled: bool | None = None


class LoginRequest(BaseModel):
    username: Username
    password: Password


class LoginResponse(BaseModel):
    token: str
    expires_at: datetime
    user: UserPublic


class ConfigurationPublic(_Public):
    id: int
    name: str
    version: int
    comment: str
    created_at: datetime
    document: dict[str, Any]


class ConfigurationCreate(BaseModel):
    name: ConfigurationName
    document: JsonObject
    comment: Text = ""


class ConfigurationExport(BaseModel):
    """The exchange format (:func:`backend.services.configurations.export_document`)."""

    name: ConfigurationName
    document: JsonObject
    comment: Text = ""
    version: Version | None = Field(None, description="ignored: an import is the next version here")
    created_at: Text | None = Field(None, description="ignored")


StationFilter = Annotated[str | None, Query(max_length=STATION_NAME_LENGTH, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                                            description="a station's runs, or 'all'; default: this station's")]


class RunStart(BaseModel):
    specimen_notes: Text = ""
    specimen_name: Annotated[str, Field(max_length=MAX_SPECIMEN_NAME_LENGTH)] | None = None
    configuration_name: ConfigurationName | None = Field(
        None, description="a saved configuration; default: the settings in use")
    configuration_version: Version | None = None


class RunStop(BaseModel):
    exit_status: Literal["success", "aborted", "failed"] = "success"
    reason: Text = ""


class RunPublic(_Public):
    id: int
    operator_id: int
    specimen_name: str | None
    specimen_notes: str
    started_at: datetime
    stopped_at: datetime | None
    exit_status: str | None
    reason: str | None
    configuration_id: int | None
    station: str                    # the station that ran it (a lab's shared database holds several)


class StepPublic(_Public):
    id: int
    journal_seq: int
    step: int                       # the run's own number, 1..N
    worker_step: int                # the worker's counter, for tracing
    activity_id: int | None         # the function or playlist it was part of
    substep: int
    iteration: int
    kind: str
    time_s: float
    target: list[Any]
    command: list[Any]
    measured_cartesian: list[Any]
    loads: list[Any]
    strokes: list[Any] | None
    forces: list[Any] | None
    commands: list[Any] | None
    converged: bool


class ActivityPublic(_Public):
    id: int
    run_id: int
    kind: str
    params: dict[str, Any]
    summary: str
    user_id: int | None
    started_at: datetime
    t_start: float
    ended_at: datetime | None
    t_end: float | None
    outcome: str | None
    reason: str | None
    steps: int = 0                  # how many of the run's steps were part of it


class StepPagePublic(BaseModel):
    total: int
    offset: int
    limit: int
    items: list[StepPublic]


class EventPublic(_Public):
    id: int
    time: datetime
    kind: str
    user_id: int | None
    run_id: int | None
    message: str
    data: dict[str, Any] | None


class SamplesPublic(BaseModel):
    columns: list[str]
    units: list[str]                # the SI unit of each column, "" for a code
    rows: list[list[float | None]]
    decimation: str


class ControlState(BaseModel):
    holder: str | None


class CommandResult(BaseModel):
    result: Any


# ---- control handover (backend.services.control_handover) ---------------------------------------
TakeoverReasonText = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1,
                                                      max_length=MAX_REASON_LENGTH)]


class TakeoverReason(BaseModel):
    """Why an admin takes control over (``POST /api/control/claim?force=true``)."""

    reason: TakeoverReasonText


class ControlRequestPublic(BaseModel):
    by: str
    to: str
    deadline: datetime
    timeout_s: float
    seconds_left: float


class ControlNotice(BaseModel):
    """A handover each page concerned says once (its ``seq`` grows), ``age_s`` seconds old."""

    seq: int
    kind: str
    message: str
    age_s: float


class ControlView(BaseModel):
    """``GET /api/control``: the holder since when, the request waiting for their answer, the
    notices of the last minute for the reader, and the handover's timings (s)."""

    holder: str | None
    since: datetime | None
    request: ControlRequestPublic | None
    notices: list[ControlNotice]
    request_timeout_s: float
    socket_watchdog_s: float
