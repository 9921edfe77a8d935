"""E-stop's own path: the session from memory, straight to the worker, the audit afterwards.

Nothing queues in front of an e-stop. The session comes from the
:class:`~backend.api.session_cache.SessionCache` (the database only on a miss,
on the cache's own threads and through this path's own connections, so an
exhausted connection pool does not hold it either); the request goes to the worker on a thread of its
own (``ESTOP_THREADS``), not in the shared threadpool where logins and other
requests wait for a token; the worker handles ``estop`` on its socket's
reading thread the moment it arrives. The audit event is written afterwards on
another thread and is best-effort: the reply waits for it at most
``AUDIT_WAIT_S`` (so whoever reads the log after the reply finds it), a
failure is logged, and the worker's answer stands either way. ``POST /api/commands/estop`` and the ``estop`` method of
``/ws/commands`` both come here; the role is the command table's (operator).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta

from fastapi import APIRouter, HTTPException, Request

from backend.api.commands import COMMANDS
from backend.api.deps import token_from
from backend.api.schemas import CommandResult
from backend.api.session_cache import SessionCache, SessionUser
from backend.db.models import User
from backend.db.session import make_engine, make_sessionmaker
from backend.services import audit, auth, runs

log = logging.getLogger(__name__)

ESTOP_TIMEOUT_S = 2.0
AUDIT_WAIT_S = 1.0
ESTOP_THREADS = 2
ROLE = COMMANDS["estop"][0]

router = APIRouter(prefix="/api/commands", tags=["commands"])


class EstopRefused(PermissionError):
    """No valid session (``status_code`` 401) or not an operator (403)."""

    def __init__(self, status_code: int, message: str):
        super().__init__(message)
        self.status_code = status_code


class EstopPath:
    """One per application (``app.state.estop_path``, made by the lifespan): the session
    cache, the e-stop threads, the audit thread."""

    def __init__(self, state):
        self.state = state
        self.engine = make_engine(state.settings.database_url)
        self.sessionmaker = make_sessionmaker(self.engine)
        self.sessions = SessionCache(self.sessionmaker, timedelta(minutes=state.settings.session_idle_minutes))
        self._send = ThreadPoolExecutor(ESTOP_THREADS, thread_name_prefix="estop")
        self._audit = ThreadPoolExecutor(1, thread_name_prefix="estop-audit")

    async def estop(self, token: str | None) -> dict:
        """Check the session's role, send ``estop``, schedule the audit; the worker's result.

        Raises
        ------
        EstopRefused
            401 without a valid session, 403 below the operator role.
        WorkerUnavailable, TimeoutError, WorkerError
            As :meth:`WorkerBridge.call`.
        """
        user = await self.sessions.resolve(token, urgent=True)
        if user is None:
            raise EstopRefused(401, "log in first")
        if not auth.has_role(user, ROLE):
            raise EstopRefused(403, f"estop needs the {ROLE} role")
        loop = asyncio.get_running_loop()
        result = await loop.run_in_executor(self._send, self.state.bridge.call, "estop", {}, ESTOP_TIMEOUT_S)
        audited = loop.run_in_executor(self._audit, self._record, user)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.shield(audited), AUDIT_WAIT_S)
        return result

    def _record(self, user: SessionUser) -> None:
        try:
            with self.sessionmaker() as session:
                audit.record(session, "command", f"{user.username}: estop",
                             user=session.get(User, user.id), run=runs.open_run(session),
                             data={"method": "estop", "params": {}})
        except Exception:  # noqa: BLE001 - best-effort: the e-stop happened; the log says why
            log.exception("the e-stop by %s reached the worker but could not be audited", user.username)

    def close(self) -> None:
        self.sessions.close()
        self._send.shutdown(wait=False, cancel_futures=True)
        self._audit.shutdown(wait=True)
        self.engine.dispose()


@router.post("/estop", response_model=CommandResult)
async def estop(request: Request) -> CommandResult:
    """Emergency stop: any operator, at any time, ahead of everything else."""
    token = token_from(request.headers, request.cookies)
    try:
        return CommandResult(result=await request.app.state.estop_path.estop(token))
    except EstopRefused as exc:       # the worker's errors are mapped by backend.api.errors
        headers = {"WWW-Authenticate": "Bearer"} if exc.status_code == 401 else None
        raise HTTPException(exc.status_code, str(exc), headers=headers) from None
