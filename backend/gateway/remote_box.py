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

from dataclasses import dataclass

DOF_COUNT = 6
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
    over loopback HTTP, under the gateway's identity (its per-start token).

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

    def __init__(self, base_url: str, token: str, step_timeout_s: float = 660.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.step_timeout_s = step_timeout_s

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
        return self._call("POST", "measured", {})["stiffness"]

    def hold(self, reason: str) -> None:
        self._call("POST", "hold", {"reason": reason[:256]})

    def close(self) -> None:
        self._call("POST", "close", {})

    def report_sessions(self, sessions: list[dict]) -> dict:
        """Tell the backend which connections are open (for ``/api/health``)."""
        return self._call("POST", "sessions", {"sessions": sessions[:64]}, timeout_s=5.0)

    def _call(self, method: str, name: str, body: dict | None = None, timeout_s: float = 10.0) -> dict:
        import json
        import urllib.error
        import urllib.request

        data = None if body is None else json.dumps(body, allow_nan=False).encode()
        request = urllib.request.Request(f"{self.base_url}/api/gateway/internal/{name}", data=data, method=method,
                                         headers={"X-Gateway-Token": self.token,
                                                  "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=timeout_s) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as exc:
            try:
                detail = json.loads(exc.read()).get("detail", exc.reason)
            except ValueError:
                detail = exc.reason
            raise RemoteRefused(detail if isinstance(detail, str) else f"refused ({exc.code})") from None
        except (OSError, ValueError) as exc:
            raise RemoteRefused(f"the backend did not answer ({exc})") from None
