"""The gateway's one way to the box: the backend's internal interface.

Both protocols (text and binary) drive the box through a ``RemoteBox``: six
control-point DOFs in SI units (m, rad, N, N·m) in the order
``[x, y, z, rx, ry, rz]``, each in ``"displacement"`` or ``"load"`` control::

    open(client, session)    claim remote control, or RemoteRefused
    check(target, modes)     RemoteRefused if a step there would be refused (nothing moves)
    step(target, modes)      -> StepResult once converged; RemoteRefused (nothing moved)
    measured()               -> (pose 6, loads 6)
    stiffness()              -> 6x6 (the mixed-mode controller's Broyden Jacobian)
    hold(reason)             the box holds (idle timeout, a client gone mid-step)
    close()                  release remote control
"""

from __future__ import annotations

import http.client
import json
import socket
import ssl
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

DOF_COUNT = 6
#: A kept-alive connection idle longer than this is not reused: uvicorn closes them after 5 s.
IDLE_REUSE_S = 2.0
MODES = ("displacement", "load")


class RemoteRefused(Exception):
    """A remote command the box did not carry out; nothing moved.

    Parameters
    ----------
    reason : str
        Why, in a few words, as the protocols put it in their refusal.
    """

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class StepResult:
    """What a converged (or held) step left.

    Attributes
    ----------
    measured : list of float
        Control-point pose, 6 values (m, rad).
    loads : list of float
        Control-point loads, 6 values (N, N·m).
    converged : bool
        Whether the step converged within its tolerances.
    """

    measured: list[float]
    loads: list[float]
    converged: bool


class BackendRemoteBox:
    """The real ``RemoteBox``: the backend's internal routes (``/api/gateway/internal/``)
    over loopback HTTP (one kept-alive connection per calling thread), under the
    gateway's identity (its per-start token).

    The backend checks the limits, sends the worker commands the gateway's role
    allows, waits for the step to end and audits each command with the session
    and the client's address. A refusal (HTTP 409) is ``RemoteRefused``; so is a
    backend that does not answer.

    Parameters
    ----------
    base_url : str
        The backend, e.g. ``http://127.0.0.1:8000``.
    token : str
        The gateway token the backend issued for this start.
    step_timeout_s : float
        Longest wait for a step's answer, s.
    """

    def __init__(self, base_url: str, token: str, step_timeout_s: float = 660.0,
                 certificate: Path | None = None):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.step_timeout_s = step_timeout_s
        parts = urllib.parse.urlsplit(self.base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"the backend URL must be http(s)://host:port, not {base_url!r}")
        if (parts.scheme == "https") != (certificate is not None):
            raise ValueError("an https backend URL goes with the backend's certificate, and only then")
        self._host, self._path = parts.hostname, parts.path
        self._port = parts.port or (443 if parts.scheme == "https" else 80)
        self._tls = None if certificate is None else pinned_context(certificate)
        self._local = threading.local()          # one connection per calling thread

    def open(self, client: str, session: str) -> None:
        self._call("POST", "open", {"client": client, "session": session})

    def check(self, target, modes) -> None:
        self._call("POST", "check", {"target": list(map(float, target)), "modes": list(modes)})

    def step(self, target, modes) -> StepResult:
        answer = self._call("POST", "step", {"target": list(map(float, target)), "modes": list(modes)},
                            timeout_s=self.step_timeout_s)
        return StepResult(measured=answer["measured"], loads=answer["loads"], converged=answer["converged"])

    def measured(self) -> tuple[list[float], list[float]]:
        answer = self._call("POST", "measured", {})
        return answer["measured"], answer["loads"]

    def stiffness(self) -> list[list[float]]:
        return self._call("POST", "stiffness", {})["stiffness"]

    def hold(self, reason: str) -> None:
        self._call("POST", "hold", {"reason": reason[:256]})

    def close(self) -> None:
        self._call("POST", "close", {})

    def report_sessions(self, sessions: list[dict]) -> dict:
        """Tell the backend which connections are open (for ``/api/health``)."""
        return self._call("POST", "sessions", {"sessions": sessions[:64]}, timeout_s=5.0)

    def _call(self, method: str, name: str, body: dict | None = None, timeout_s: float = 10.0) -> dict:
        data = None if body is None else json.dumps(body, allow_nan=False).encode()
        try:
            connection = self._connection(timeout_s)
            connection.request(method, f"{self._path}/api/gateway/internal/{name}", body=data,
                               headers={"X-Gateway-Token": self.token, "Content-Type": "application/json"})
            response = connection.getresponse()
            payload = response.read()
        except (OSError, http.client.HTTPException) as exc:
            self._drop()
            raise RemoteRefused(f"the backend did not answer ({exc})") from None
        self._local.used_at = time.monotonic()
        if response.will_close:
            self._drop()
        try:
            answer = json.loads(payload)
        except ValueError:
            raise RemoteRefused(f"the backend answered {response.status} with no JSON") from None
        if response.status >= 400:
            detail = answer.get("detail", response.reason) if isinstance(answer, dict) else response.reason
            raise RemoteRefused(detail if isinstance(detail, str) else f"refused ({response.status})")
        return answer

    def _connection(self, timeout_s: float) -> http.client.HTTPConnection:
        """This thread's kept-alive connection to the backend: a new TCP connection per
        call cost more than the call. One that lay idle longer than ``IDLE_REUSE_S``
        (the server may be closing it) is replaced before use, so a request is never
        sent twice."""
        local = self._local
        connection = getattr(local, "connection", None)
        if connection is not None and time.monotonic() - local.used_at > IDLE_REUSE_S:
            self._drop()
            connection = None
        if connection is None:
            connection = (http.client.HTTPConnection(self._host, self._port, timeout=timeout_s)
                          if self._tls is None else
                          http.client.HTTPSConnection(self._host, self._port, timeout=timeout_s, context=self._tls))
            connection.connect()
            connection.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            local.connection = connection
        connection.sock.settimeout(timeout_s)
        return connection

    def _drop(self) -> None:
        connection = getattr(self._local, "connection", None)
        self._local.connection = None
        if connection is not None:
            connection.close()


def pinned_context(certificate: Path) -> ssl.SSLContext:
    """TLS to the backend on loopback trusting exactly its own certificate (``serve
    --tls-cert``): the file is the only trust anchor (a CA-signed leaf too, with
    partial chains allowed), and no host name is checked, since a lab's certificate
    names the lab's host, not 127.0.0.1."""
    context = ssl.create_default_context(cafile=str(certificate))
    context.check_hostname = False
    context.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN
    return context
