"""E-stop's and fault reset's own path: the session from memory, straight to the worker, the audit afterwards.

Nothing queues in front of an e-stop, and neither answer waits on the
database. The session comes from the
:class:`~backend.api.session_cache.SessionCache` (the database only on a miss,
read only, on the cache's own threads and through this path's own
connections, so an exhausted connection pool does not hold it either); the
request goes to the worker on a thread of its own (``ESTOP_THREADS``), not in
the shared threadpool where logins and other requests wait for a token; the
worker handles ``estop`` on its socket's reading thread the moment it arrives.
A fault reset, which only the holder of control may send, reads who holds
control (a read: in WAL mode it never waits for another connection's write
lock) and calls the worker on a thread of its own, never in front of an
e-stop. The audit event is written afterwards on another thread, and the
answer does not wait for it: it is best effort, a failure is logged with who
sent what, and the worker's answer stands either way. A read of the log
waits for the audits still being written, at most ``AUDIT_WAIT_S``
(:meth:`EstopPath.settle`), so whoever reads it after the answer finds them.
``POST /api/commands/estop`` and ``POST /api/commands/fault_reset``, and the
same methods of ``/ws/commands``, come here; the roles and the control check
are the command table's (:mod:`backend.api.commands`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import timedelta
from typing import Annotated, Literal

from fastapi import APIRouter, Body, HTTPException, Request

from backend.api.commands import COMMANDS, authorize
from backend.api.deps import token_from
from backend.api.schemas import CommandResult, JsonObject
from backend.api.session_cache import SessionCache, SessionUser
from backend.db.models import User
from backend.db.session import make_engine, make_sessionmaker
from backend.services import audit, auth, runs
from backend.runtime.station import NoSuchBox

log = logging.getLogger(__name__)

ESTOP_TIMEOUT_S = 2.0
RESET_TIMEOUT_S = 10.0          # the bridge's usual wait for an answer
AUDIT_WAIT_S = 1.0              # a read of the log waits this long at most for this path's audits
ESTOP_THREADS = 3            # one per box of a station of three
ROLE = COMMANDS["estop"][0]
# The worker commands that take this path rather than the generic one.
DIRECT_METHODS = frozenset({"estop", "fault_reset"})

router = APIRouter(prefix="/api/commands", tags=["commands"])
# A station's e-stops and resets: every box's, or one box's (before /api/boxes/{box}/commands/{method}).
station_router = APIRouter(prefix="/api", tags=["station"])


class EstopRefused(PermissionError):
    """No valid session (``status_code`` 401) or not an operator (403)."""

    def __init__(self, status_code: int, message: str):
        super().__init__(message)
        self.status_code = status_code


class EstopPath:
    """One per application (``app.state.estop_path``, made by the lifespan): the session
    cache, the e-stop threads, the fault reset's thread, the audit thread."""

    def __init__(self, state):
        self.state = state
        self.engine = make_engine(state.settings.database_url)
        self.sessionmaker = make_sessionmaker(self.engine, state.settings.station_name)
        self.sessions = SessionCache(self.sessionmaker, timedelta(minutes=state.settings.session_idle_minutes))
        self._send = ThreadPoolExecutor(ESTOP_THREADS, thread_name_prefix="estop")
        self._reset = ThreadPoolExecutor(1, thread_name_prefix="fault-reset")
        self._audit = ThreadPoolExecutor(1, thread_name_prefix="estop-audit")
        self._last_audit: Future | None = None

    async def _user(self, token: str | None) -> SessionUser:
        user = await self.sessions.resolve(token, urgent=True)
        if user is None:
            raise EstopRefused(401, "log in first")
        return user

    async def estop(self, token: str | None, boxes: list[str] | None = None) -> dict:
        """Check the session's role, send ``estop``, schedule the audit; the worker's result.

        ``boxes``: the station's boxes to stop (each on its own thread, all at once), whose
        results come keyed by box; None: box A alone, its result as for one box.

        Raises
        ------
        EstopRefused
            401 without a valid session, 403 below the operator role.
        WorkerUnavailable, TimeoutError, WorkerError
            As :meth:`WorkerBridge.call`.
        """
        user = await self._user(token)
        if not auth.has_role(user, ROLE):
            raise EstopRefused(403, f"estop needs the {ROLE} role")
        if boxes is None:
            result = await asyncio.get_running_loop().run_in_executor(
                self._send, self.state.bridge.call, "estop", {}, ESTOP_TIMEOUT_S)
            self._schedule_audit(user, "estop", {})
            return result
        loop = asyncio.get_running_loop()
        sent = {box: loop.run_in_executor(self._send, self._bridge(box).call, "estop", {}, ESTOP_TIMEOUT_S)
                for box in boxes}
        results = await self._gather(sent)
        self._schedule_audit(user, "estop", {"boxes": list(boxes)})
        return results

    def _bridge(self, box: str):
        return self.state.station.box(box).bridge

    @staticmethod
    async def _gather(sent: dict) -> dict:
        """Every box's answer; a box that failed raises after the others were waited for."""
        answers = await asyncio.gather(*sent.values(), return_exceptions=True)
        for answer in answers:
            if isinstance(answer, BaseException):
                raise answer
        return dict(zip(sent, answers))

    async def fault_reset(self, token: str | None, params: dict, boxes: list[str] | None = None) -> dict:
        """Check the session's role and that it holds control, send ``fault_reset``,
        schedule the audit; the worker's result.

        Raises
        ------
        EstopRefused
            401 without a valid session.
        CommandRefused
            Below the operator role, or not holding control (:func:`backend.api.commands.authorize`).
        WorkerUnavailable, TimeoutError, WorkerError
            As :meth:`WorkerBridge.call`.
        """
        user = await self._user(token)
        result = await asyncio.get_running_loop().run_in_executor(self._reset, self._send_reset, user, params,
                                                                  boxes)
        self._schedule_audit(user, "fault_reset", params if boxes is None else {**params, "boxes": list(boxes)})
        return result

    def _send_reset(self, user: SessionUser, params: dict, boxes: list[str] | None = None):
        """One box's reset (box A's result, ``boxes`` None), or each of ``boxes`` in turn, keyed by box."""
        with self.sessionmaker() as session:
            authorize(session, user, "fault_reset")
        if boxes is None:
            return self.state.bridge.call("fault_reset", params, RESET_TIMEOUT_S)
        return {box: self._bridge(box).call("fault_reset", params, RESET_TIMEOUT_S) for box in boxes}

    def _schedule_audit(self, user: SessionUser, method: str, params: dict) -> None:
        self._last_audit = self._audit.submit(self._record, user, method, params)

    def _record(self, user: SessionUser, method: str, params: dict) -> None:
        try:
            with self.sessionmaker() as session:
                audit.record(session, "command", f"{user.username}: {method}",
                             user=session.get(User, user.id), run=runs.open_run(session),
                             data={"method": method, "params": params})
        except Exception:  # noqa: BLE001 - best-effort: the command happened; the log says why
            log.exception("the %s by %s (params %s) reached the worker but could not be audited",
                          method, user.username, params)

    def settle(self, timeout_s: float = AUDIT_WAIT_S) -> None:
        """Wait until the audits scheduled so far are written (or failed), at most ``timeout_s``
        (call off the event loop: a read of the log does, before it reads)."""
        pending = self._last_audit
        if pending is not None:
            with contextlib.suppress(TimeoutError):
                pending.result(timeout_s)

    def close(self) -> None:
        self.sessions.close()
        self._send.shutdown(wait=False, cancel_futures=True)
        self._reset.shutdown(wait=False, cancel_futures=True)
        self._audit.shutdown(wait=True)
        self.engine.dispose()


def _refused(exc: EstopRefused) -> HTTPException:
    headers = {"WWW-Authenticate": "Bearer"} if exc.status_code == 401 else None
    return HTTPException(exc.status_code, str(exc), headers=headers)


@router.post("/estop", response_model=CommandResult)
async def estop(request: Request) -> CommandResult:
    """Emergency stop: any operator, at any time, ahead of everything else."""
    token = token_from(request.headers, request.cookies)
    try:
        return CommandResult(result=await request.app.state.estop_path.estop(token))
    except EstopRefused as exc:       # the worker's errors are mapped by backend.api.errors
        raise _refused(exc) from None


@router.post("/fault_reset", response_model=CommandResult)
async def fault_reset(request: Request, params: Annotated[JsonObject | None, Body()] = None) -> CommandResult:
    """Clear a fault (an e-stop's too): the holder of control; the answer never waits on the database.

    Refusals: no session 401, role 403, control 409 (:mod:`backend.api.errors`, as for
    every command), and the worker's.
    """
    token = token_from(request.headers, request.cookies)
    try:
        return CommandResult(result=await request.app.state.estop_path.fault_reset(token, params or {}))
    except EstopRefused as exc:
        raise _refused(exc) from None


def _require_box(request: Request, box_id: str) -> None:
    """Refuse (NoSuchBox: 404) a box the station does not have."""
    if box_id not in request.app.state.station.boxes:
        raise NoSuchBox(f"no box {box_id!r} in this station (boxes: {', '.join(request.app.state.station.ids)})")


@station_router.post("/station/estop", response_model=CommandResult)
async def station_estop(request: Request) -> CommandResult:
    """Emergency stop of every box of the station: any operator, at any time (each box's worker
    also holds the others through the station's hold word)."""
    token = token_from(request.headers, request.cookies)
    try:
        return CommandResult(result=await request.app.state.estop_path.estop(token, request.app.state.station.ids))
    except EstopRefused as exc:
        raise _refused(exc) from None


@station_router.post("/station/reset", response_model=CommandResult)
async def station_reset(request: Request) -> CommandResult:
    """Clear the faults of every box (a station hold, an e-stop's): the holder of control."""
    token = token_from(request.headers, request.cookies)
    try:
        return CommandResult(result=await request.app.state.estop_path.fault_reset(
            token, {}, request.app.state.station.ids))
    except EstopRefused as exc:
        raise _refused(exc) from None


@station_router.post("/boxes/{box_id}/commands/estop", response_model=CommandResult)
async def box_estop(box_id: Literal["A", "B", "C"], request: Request) -> CommandResult:
    """One box's e-stop (the others hold by the station's hold word when hold-all is on)."""
    token = token_from(request.headers, request.cookies)
    _require_box(request, box_id)
    try:
        return CommandResult(result=await request.app.state.estop_path.estop(token, [box_id]))
    except EstopRefused as exc:
        raise _refused(exc) from None


@station_router.post("/boxes/{box_id}/commands/fault_reset", response_model=CommandResult)
async def box_fault_reset(box_id: Literal["A", "B", "C"], request: Request,
                          params: Annotated[JsonObject | None, Body()] = None) -> CommandResult:
    """One box's fault reset: the holder of control."""
    token = token_from(request.headers, request.cookies)
    _require_box(request, box_id)
    try:
        return CommandResult(result=await request.app.state.estop_path.fault_reset(token, params or {}, [box_id]))
    except EstopRefused as exc:
        raise _refused(exc) from None
