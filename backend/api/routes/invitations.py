"""Viewer invitations (:mod:`backend.services.invitations`): the admin's API.

- ``POST /api/invitations`` (admin): ``{label, hours, run_id?}`` → the invitation,
  its token (shown once) and the link to hand out, ``<base>/invite/<token>``
  (its pages: :mod:`backend.api.routes.invitation_links`).
- ``GET /api/invitations`` (admin): the active ones (``?all=true``: also the
  expired and revoked); ``POST /api/invitations/{id}/revoke`` (admin): revoked,
  its sessions ended.
"""
from __future__ import annotations

from datetime import datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Path, Request, status
from pydantic import BaseModel, Field

from backend.api.deps import AdminUser, SessionDep
from backend.services import invitations

router = APIRouter(tags=["invitations"])

InvitationId = Annotated[int, Path(ge=1, le=2**63 - 1)]


class InvitationCreate(BaseModel):
    """What the admin asks for: for whom, for how long (h), optionally one open run."""

    label: str = Field(min_length=1, max_length=100, description="whom the invitation is for")
    hours: float = Field(24.0, ge=5 / 60, le=30 * 24, description="its lifetime, h (5 min to 30 days)")
    run_id: int | None = Field(None, ge=1, le=2**63 - 1, description="only while this run is open")


class InvitationPublic(BaseModel):
    id: int
    label: str
    role: str
    run_id: int | None
    created_by: int | None
    created_at: datetime
    expires_at: datetime
    revoked_at: datetime | None
    uses: int
    last_used_at: datetime | None
    state: str


class GuestPublic(BaseModel):
    """``/api/auth/me`` for a session opened by an invitation: a viewer with no account."""

    username: str
    role: str
    disabled: bool = False
    guest: bool = True
    invitation_id: int
    run_id: int | None
    expires_at: datetime

    @classmethod
    def of(cls, guest: invitations.Guest) -> GuestPublic:
        return cls(username=guest.username, role=guest.role, invitation_id=guest.invitation_id,
                   run_id=guest.run_id, expires_at=guest.expires_at)


class InvitationCreated(BaseModel):
    invitation: InvitationPublic
    token: str
    link: str


def _base_url(request: Request) -> str:
    """The app's own URL, under the proxy's scheme, host and sub-path when one forwards to it."""
    return str(request.base_url).rstrip("/")


@router.post("/api/invitations", response_model=InvitationCreated, status_code=status.HTTP_201_CREATED)
def create_invitation(body: InvitationCreate, request: Request, session: SessionDep, admin: AdminUser):
    created = invitations.create(session, admin, body.label, timedelta(hours=body.hours), body.run_id)
    return InvitationCreated(invitation=InvitationPublic(**invitations.describe(created.invitation)),
                             token=created.token, link=f"{_base_url(request)}/invite/{created.token}")


@router.get("/api/invitations", response_model=list[InvitationPublic])
def list_invitations(session: SessionDep, admin: AdminUser, all: bool = False):  # noqa: A002 - the query's name
    return invitations.list_invitations(session, include_ended=all)


@router.post("/api/invitations/{invitation_id}/revoke", response_model=InvitationPublic)
def revoke_invitation(invitation_id: InvitationId, session: SessionDep, admin: AdminUser):
    return invitations.revoke(session, admin, invitation_id)
