"""Handing control over, as on a multi-user machine tool: requests, answers, and the hold.

An operator who does not hold control asks for it (:func:`request`); the
holder's page shows the request with the time left, and the holder accepts
(:func:`accept`: control passes to the requester) or declines (:func:`decline`).
Unanswered, it lapses after ``Settings.control_request_timeout_s``
(:func:`lapse_due`, called by every read and by the control watch). One request
waits at a time; the requester may withdraw it. An admin takes over with a
reason instead (:func:`claim` with ``force``), and a holder whose session ends
loses control (:func:`session_ended`: logout, expiry, pages closed past the
watchdog; see :mod:`backend.runtime.control_watch`).

Whenever control leaves someone who did not hand it over by a plain release,
the box holds first (:func:`hold_box`: the worker's ``cancel``, as the safe-start
panel's *Cancel motion*): no motion in flight passes to another person's
responsibility. Pressure stays as it is (holding under pressure is the safe
state of a specimen under load).

The pending request and the notices (what each page toasts once: "B's request
lapsed", "admin took control: <reason>") live in memory in this process
(:class:`Handover`): they concern the next few seconds only. The lease itself
is :mod:`backend.services.control`'s row, and every change of it and every
request, answer and lapse is an audit event (kinds ``control-*``).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy.orm import Session

from backend.db.models import User, utcnow
from backend.runtime.bridge import WorkerUnavailable
from backend.services import audit, control
from backend.services.auth import require_role
from control_worker.worker.client import WorkerError

log = logging.getLogger(__name__)

NOTICE_LIFETIME_S = 60.0        # a page that polls later than this after a notice does not see it
MAX_NOTICES = 32
# Phases in which the box already holds: no cancel is sent (control_worker/worker/service.py PHASES).
HOLDING_PHASES = frozenset({"idle", "fault", "e-stop", "stopped", "watchdog-hold"})
HOLD_TIMEOUT_S = 2.0            # each worker call of the hold: a hung worker delays a handover no longer


class HandoverRefused(RuntimeError):
    """A request, answer or withdrawal that does not apply now (409, with the reason)."""


@dataclass
class PendingRequest:
    """``by`` asks ``to`` (the holder) for control until ``deadline`` (monotonic, s)."""

    by: str
    by_id: int
    to: str
    to_id: int
    timeout_s: float
    deadline: float
    deadline_utc: datetime

    def seconds_left(self, now: float) -> float:
        return max(0.0, self.deadline - now)

    def view(self, now: float) -> dict:
        return {"by": self.by, "to": self.to, "deadline": self.deadline_utc, "timeout_s": self.timeout_s,
                "seconds_left": round(self.seconds_left(now), 1)}


@dataclass
class Notice:
    """One thing every page concerned toasts once: ``audience`` None is everybody."""

    seq: int
    kind: str
    message: str
    audience: frozenset[str] | None
    at: float


class Handover:
    """The pending request and the recent notices, for one backend process.

    Every change runs under :attr:`lock` (a request thread or the control watch's):
    two answers to one request cannot both act.
    """

    def __init__(self, request_timeout_s: float, on_hold: Callable[[str], None] | None = None,
                 other_boxes: Callable[[], dict] | None = None):
        self.request_timeout_s = request_timeout_s
        self.on_hold = on_hold          # what else stops when control changes hands (remote control)
        self.other_boxes = other_boxes  # the station's other boxes' bridges by id: they hold too
        self.lock = threading.RLock()
        self.pending: PendingRequest | None = None
        self._notices: deque[Notice] = deque(maxlen=MAX_NOTICES)
        self._seq = itertools.count(1)

    def hold(self, bridge, why: str) -> dict:
        """Control changes hands without a plain Release: the box holds (:func:`hold_box`), and
        :attr:`on_hold` stops what the last holder left running (remote control: a coordinator
        they let step the box must not go on under the new holder, or under nobody). What
        :func:`hold_box` did, for the audit; in a station every box holds, the others' under
        ``boxes``."""
        held = hold_box(bridge)
        others = self.other_boxes() if self.other_boxes is not None else {}
        if others:
            held = {**held, "boxes": {box: hold_box(other) for box, other in others.items()}}
        if self.on_hold is not None:
            try:
                self.on_hold(why)
            except Exception:  # noqa: BLE001 - the box already holds; the handover goes on
                log.exception("stopping what the last holder left running failed (%s)", why)
        return held

    def notify(self, kind: str, message: str, audience: set[str] | None = None) -> None:
        with self.lock:
            self._notices.append(Notice(next(self._seq), kind, message,
                                        None if audience is None else frozenset(audience), time.monotonic()))

    def notices_for(self, username: str | None, now: float | None = None) -> list[dict]:
        """The notices of the last :data:`NOTICE_LIFETIME_S` that ``username`` should see, oldest first."""
        now = time.monotonic() if now is None else now
        with self.lock:
            return [{"seq": n.seq, "kind": n.kind, "message": n.message, "age_s": round(now - n.at, 1)}
                    for n in self._notices
                    if now - n.at <= NOTICE_LIFETIME_S and (n.audience is None or username in n.audience)]


def hold_box(bridge) -> dict:
    """Cancel any motion: the worker's ``cancel`` ends the plan and the step where they are,
    the box holding at its measured strokes; pressure unchanged. What was done, for the audit:
    ``{"phase": <before>, "cancelled": bool}``, or ``{"error": ...}`` when the worker could
    not be asked (then it holds by its own watchdog once the backend's heartbeats stop)."""
    try:
        status = bridge.call("status", timeout_s=HOLD_TIMEOUT_S)
        phase = status.get("phase") if isinstance(status, dict) else None     # unknown: cancel all the same
        if phase in HOLDING_PHASES:
            return {"phase": phase, "cancelled": False}
        bridge.call("cancel", {"by": "the control handover"}, timeout_s=HOLD_TIMEOUT_S)
        return {"phase": phase, "cancelled": True}
    except (WorkerUnavailable, WorkerError, TimeoutError) as exc:
        log.warning("holding the box at a handover failed: %s", exc)
        return {"error": str(exc)}


def holding_text(held: dict) -> str:
    if held.get("cancelled"):
        return f"motion cancelled ({held['phase']}): the box holds"
    if "error" in held:
        return f"the worker did not answer ({held['error']})"
    return "the box holds"


def current_request(handover: Handover, session: Session, now: float | None = None) -> PendingRequest | None:
    """The pending request, after a lapse is due (audited) and dropping one whose holder no
    longer holds control (released, demoted, taken over elsewhere)."""
    with handover.lock:
        lapse_due(handover, session, now)
        pending = handover.pending
        if pending is None:
            return None
        current = control.lease(session)
        if current is None or current.holder_id != pending.to_id:
            handover.pending = None
            holder = control.holder(session)
            handover.notify("control-request-ended",
                            f"your request ended: {pending.to} no longer holds control"
                            + ("" if holder is None else f" ({holder.username} does)"), {pending.by})
            return None
        return pending


def lapse_due(handover: Handover, session: Session, now: float | None = None) -> bool:
    """End the pending request when its time is up (audited ``control-lapse``); whether it did."""
    now = time.monotonic() if now is None else now
    with handover.lock:
        pending = handover.pending
        if pending is None or now < pending.deadline:
            return False
        handover.pending = None
        message = (f"{pending.by}'s request for control lapsed: {pending.to} did not answer "
                   f"within {pending.timeout_s:g} s")
        audit.add(session, "control-lapse", message, user=session.get(User, pending.by_id),
                  data={"by": pending.by, "holder": pending.to, "timeout_s": pending.timeout_s})
        session.commit()
        handover.notify("control-lapse", message, {pending.by, pending.to})
        return True


def request(handover: Handover, session: Session, user: User) -> PendingRequest:
    """``user`` asks the holder for control (audited ``control-request``); asking again while
    one's own request waits returns it.

    Raises
    ------
    InsufficientRole
        A viewer.
    HandoverRefused
        Nobody holds control (claim it), ``user`` holds it, or another request waits.
    """
    require_role(user, "operator")
    with handover.lock:
        pending = current_request(handover, session)
        holder = control.holder(session)
        if holder is None:
            raise HandoverRefused("nobody holds control: claim it")
        if holder.id == user.id:
            raise HandoverRefused("you hold control already")
        if pending is not None:
            if pending.by_id == user.id:
                return pending
            raise HandoverRefused(f"{pending.by} asked {holder.username} for control first; try again "
                                  f"after their answer (at most {pending.seconds_left(time.monotonic()):.0f} s)")
        timeout_s = handover.request_timeout_s
        pending = PendingRequest(by=user.username, by_id=user.id, to=holder.username, to_id=holder.id,
                                 timeout_s=timeout_s, deadline=time.monotonic() + timeout_s,
                                 deadline_utc=utcnow() + timedelta(seconds=timeout_s))
        audit.add(session, "control-request", f"{user.username} asked {holder.username} for control",
                  user=user, data={"by": user.username, "holder": holder.username, "timeout_s": timeout_s})
        session.commit()
        handover.pending = pending
        handover.notify("control-request", f"{user.username} asks for control: accept or decline in the status "
                        f"bar within {timeout_s:g} s", {holder.username})
        return pending


def _answerable(handover: Handover, session: Session, user: User) -> PendingRequest:
    pending = current_request(handover, session)
    if pending is None:
        raise HandoverRefused("no request for control is waiting (it may have lapsed)")
    if pending.to_id != user.id:
        raise control.NotInControl(f"{user.username} does not hold control: only {pending.to} answers")
    return pending


def accept(handover: Handover, bridge, session: Session, user: User) -> User:
    """The holder ``user`` hands control to the requester: the box holds first, then the lease
    passes (audited ``control-handover``). The new holder."""
    with handover.lock:
        pending = _answerable(handover, session, user)
        taker = session.get(User, pending.by_id)
        handover.pending = None
        if taker is None or taker.disabled:
            raise HandoverRefused(f"{pending.by} may no longer hold control")
        held = handover.hold(bridge, f"{user.username} handed control to {taker.username}")
        control.hand_over(session, user, taker, held=held)
        handover.notify("control-handover",
                        f"{user.username} handed control to {taker.username}; {holding_text(held)}")
        return taker


def decline(handover: Handover, session: Session, user: User) -> None:
    """The holder ``user`` keeps control (audited ``control-decline``); the requester is told."""
    with handover.lock:
        pending = _answerable(handover, session, user)
        handover.pending = None
        message = f"{user.username} declined {pending.by}'s request for control"
        audit.add(session, "control-decline", message, user=user,
                  data={"by": pending.by, "holder": user.username})
        session.commit()
        handover.notify("control-decline", message, {pending.by})


def withdraw(handover: Handover, session: Session, user: User) -> None:
    """The requester takes their request back (audited ``control-withdraw``)."""
    with handover.lock:
        pending = current_request(handover, session)
        if pending is None or pending.by_id != user.id:
            raise HandoverRefused(f"{user.username} has no request for control waiting")
        handover.pending = None
        message = f"{user.username} withdrew their request for control"
        audit.add(session, "control-withdraw", message, user=user, data={"by": user.username, "holder": pending.to})
        session.commit()
        handover.notify("control-withdraw", message, {pending.to})


def claim(handover: Handover, bridge, session: Session, user: User, force: bool = False,
          reason: str | None = None) -> None:
    """:func:`control.claim`, the box held first when control leaves somebody else (a takeover,
    or a holder whose sessions ended); a takeover tells the previous holder why."""
    with handover.lock:
        previous = control.displaces(session, user, force)
        taken_over = previous is not None and not previous.disabled and control.has_active_session(session, previous)
        if taken_over and not (reason or "").strip():
            raise ValueError("taking control over needs a reason")
        held = None if previous is None else handover.hold(
            bridge, f"{user.username} took control from {previous.username}")
        control.claim(session, user, force=force, reason=reason, held=held)
        if previous is None:
            return
        pending, handover.pending = handover.pending, None
        if taken_over:
            handover.notify("control-takeover", f"admin {user.username} took control from {previous.username}: "
                            f"{reason.strip()}; {holding_text(held)}")
        if pending is not None and pending.by_id != user.id:
            handover.notify("control-request-ended", f"your request ended: {user.username} took control",
                            {pending.by})


def release(handover: Handover, session: Session, user: User) -> bool:
    """:func:`control.release`; a waiting requester is told control is free."""
    with handover.lock:
        if not control.release(session, user):
            return False
        pending, handover.pending = handover.pending, None
        if pending is not None:
            handover.notify("control-request-ended", f"{user.username} released control: claim it now",
                            {pending.by})
        return True


def session_ended(handover: Handover, bridge, session: Session, user: User, cause: str) -> bool:
    """``user``'s session ended (``cause``): if they hold control, the box holds and control is
    released (audited ``control-session-ended``), and every page is told. Whether it was released."""
    with handover.lock:
        current = control.lease(session)
        if current is None or current.holder_id != user.id:
            return False
        held = handover.hold(bridge, f"{user.username} left ({cause})")
        if not control.release_ended(session, user, cause, held=held):
            return False
        handover.pending = None
        handover.notify("control-session-ended",
                        f"{user.username} left ({cause}): control is free; {holding_text(held)}, "
                        "pressure unchanged")
        return True
