"""Who is watching: the sessions with a telemetry socket open, each a user or an invitation.

The telemetry websocket joins on subscribing and leaves when it ends; one
session's sockets (the shell's and a page's own) count once, watching since
its first socket opened. In memory, on the event loop only (no lock).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from backend.db.models import utcnow


@dataclass
class Watcher:
    """One session watching: ``who`` (a username, or ``guest: <label>``), ``kind`` ``"user"`` or
    ``"invitation"``, since when (UTC), and how many of its sockets are open."""

    who: str
    kind: str
    invitation_id: int | None
    since: datetime
    sockets: int = 0


class Watchers:
    """The sessions watching now, keyed by a session key (the token's hash)."""

    def __init__(self):
        self._by_key: dict[str, Watcher] = {}

    def join(self, key: str, who: str, invitation_id: int | None, now: datetime | None = None) -> None:
        """A telemetry socket of session ``key`` opened."""
        watcher = self._by_key.get(key)
        if watcher is None:
            kind = "user" if invitation_id is None else "invitation"
            watcher = self._by_key[key] = Watcher(who, kind, invitation_id, now or utcnow())
        watcher.sockets += 1

    def leave(self, key: str) -> None:
        """A telemetry socket of session ``key`` closed."""
        watcher = self._by_key.get(key)
        if watcher is None:
            return
        watcher.sockets -= 1
        if watcher.sockets <= 0:
            del self._by_key[key]

    def listing(self) -> list[dict]:
        """Who watches, longest first: ``{who, kind, invitation_id, since}``."""
        ordered = sorted(self._by_key.values(), key=lambda watcher: watcher.since)
        return [{"who": w.who, "kind": w.kind, "invitation_id": w.invitation_id, "since": w.since}
                for w in ordered]
