"""Request and response bodies (a schema family per entity)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class UserPublic(_Public):
    id: int
    username: str
    role: str
    disabled: bool
    created_at: datetime


class UserCreate(BaseModel):
    username: str
    password: str
    role: Literal["viewer", "operator", "admin"] = "viewer"


class UserUpdate(BaseModel):
    password: str | None = None
    role: Literal["viewer", "operator", "admin"] | None = None
    disabled: bool | None = None


class LoginRequest(BaseModel):
    username: str
    password: str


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
    name: str
    document: dict[str, Any]
    comment: str = ""


class RunStart(BaseModel):
    specimen_notes: str = ""
    specimen_name: str | None = None
    configuration_name: str | None = Field(None, description="a saved configuration; default: the settings in use")
    configuration_version: int | None = None


class RunStop(BaseModel):
    exit_status: Literal["success", "aborted", "failed"] = "success"
    reason: str = ""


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


class StepPublic(_Public):
    id: int
    journal_seq: int
    step: int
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
    rows: list[list[float | None]]
    decimation: str


class ControlState(BaseModel):
    holder: str | None


class CommandResult(BaseModel):
    result: Any
