"""A remote step watched for its client going away (both protocols' servers).

The box's ``step`` blocks the connection's thread until the step ends; a client that
disconnects meanwhile must leave the box holding at once, not after the step. So the
step runs on a thread of its own and the connection's thread looks every
:data:`STEP_WATCH_PERIOD_S` for the client's end of file. The steps of several boxes of a
station at once (a text proposal naming several) are each watched so; the first to see the
client gone holds the station (every box), once.
"""

from __future__ import annotations

import logging
import select
import socket
import threading

from backend.gateway.remote_box import RemoteRefused

log = logging.getLogger(__name__)

#: How often a running step looks for its client having gone, s.
STEP_WATCH_PERIOD_S = 0.05


class ClientGoneMidStep(Exception):
    """The client went away during a step; the box was told to hold then."""


class WatchedBox:
    """The box, with each step watched for its client going away.

    The step runs on its own thread; the connection's thread looks every
    ``STEP_WATCH_PERIOD_S`` for the client's end of file, and on it holds the box
    at once (the step is cut short, ``hold_reason``), waits for the step to end and
    raises :class:`ClientGoneMidStep`. Everything else is the box's.

    Parameters
    ----------
    box : RemoteBox
    conn : socket.socket
        The client's connection.
    name : str
        For the log and the step thread's name.
    hold_reason : str
        What the hold says when the client goes mid-step.
    """

    def __init__(self, box, conn: socket.socket, name: str, hold_reason: str):
        self._box, self._conn, self._name, self._hold_reason = box, conn, name, hold_reason
        self._held = False                            # the client went and the station was held
        self._lock = threading.Lock()

    def __getattr__(self, attribute):
        return getattr(self._box, attribute)

    def step(self, target, modes, **where):
        """The box's step (``where``: the station box it addresses, ``remote_box``), watched.

        Once the client is gone and the station held (by this step's watch or another box's),
        no step of this connection is sent any more, and one that ran meanwhile is answered
        as cut short too: nothing moves after the hold for a client that left."""
        with self._lock:
            if self._held:
                raise ClientGoneMidStep()
        outcome: dict = {}

        def run() -> None:
            try:
                outcome["result"] = self._box.step(target, modes, **where)
            except BaseException as error:            # handed to the connection's thread
                outcome["error"] = error

        stepping = threading.Thread(target=run, name=f"{self._name}-step", daemon=True)
        stepping.start()
        gone = False
        while stepping.is_alive():
            stepping.join(STEP_WATCH_PERIOD_S)
            if not gone and stepping.is_alive() and self._client_gone():
                gone = True
                self._hold_once()
        if gone or self._held:
            raise ClientGoneMidStep()
        if "error" in outcome:
            raise outcome["error"]
        return outcome["result"]

    def _hold_once(self) -> None:
        """Hold the station for the client gone, unless a step of another box of it already did."""
        with self._lock:
            held, self._held = self._held, True
        if held:
            return
        log.warning("gateway: %s disconnected mid-step; the box holds", self._name)
        try:
            self._box.hold(self._hold_reason)
        except RemoteRefused as refused:
            log.error("gateway: could not hold the box: %s", refused.reason)

    def _client_gone(self) -> bool:
        readable, _, _ = select.select([self._conn], [], [], 0)
        if not readable:
            return False
        try:
            return self._conn.recv(1, socket.MSG_PEEK) == b""
        except OSError:
            return True
