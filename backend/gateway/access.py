"""The gateway's safety rules, shared by the text and the binary servers (report §5.4.3).

- a client address allow-list (loopback by default);
- an optional API key (text protocol: open-session's third token);
- a maximum message size;
- an idle timeout after which the box holds and the session ends;
- an open timeout: a connection that has not opened a session within it is closed,
  so that sockets left idle cannot keep the connection slots from a coordinator;
- a write timeout: a client that stops reading is disconnected;
- one remote controller at a time, across both protocols (``SingleController``).

Remote control itself is enabled by an operator (``POST /api/gateway/remote-control``)
or by ``lbcb-om serve --remote-control``; the backend refuses every remote command
otherwise, and the local e-stop wins over all of them (the worker refuses motion).
"""

from __future__ import annotations

import hmac
import ipaddress
import threading
from dataclasses import dataclass

from backend.gateway.remote_box import RemoteRefused

LOOPBACK = ("127.0.0.0/8", "::1/128")

#: How long an ``open`` waits for the slot while another session holds it, s: a
#: coordinator that reconnects right after DIE or close-session must not be refused
#: because the gateway's thread for its old connection has not run yet (seen under load).
HANDOVER_GRACE_S = 2.0


@dataclass(frozen=True)
class AccessPolicy:
    """Who may connect and how long a connection may take.

    Parameters
    ----------
    allowed_clients : tuple of str
        Networks (CIDR) whose addresses may connect; loopback by default.
    api_key : str or None
        The key a session must present, or None for none.
    max_message_bytes : int
        Largest message accepted (text: one line with its end).
    idle_timeout_s : float
        Seconds without a message after which the box holds and the session ends.
    write_timeout_s : float
        Seconds a reply may wait for a client that does not read before it is dropped.
    max_connections : int
        Connections open at once per server (each holds at most one message buffer).
    open_timeout_s : float
        Seconds a connection may take to open its session (text: open-session accepted;
        binary: its size header) before it is closed; a coordinator sends that first.
    """

    allowed_clients: tuple[str, ...] = LOOPBACK
    api_key: str | None = None
    max_message_bytes: int = 4096
    idle_timeout_s: float = 300.0
    write_timeout_s: float = 10.0
    max_connections: int = 8
    open_timeout_s: float = 15.0

    def __post_init__(self):
        networks = tuple(ipaddress.ip_network(net, strict=False) for net in self.allowed_clients)
        object.__setattr__(self, "_networks", networks)
        if self.max_message_bytes < 64:
            raise ValueError("max_message_bytes must be at least 64")
        if self.idle_timeout_s <= 0 or self.write_timeout_s <= 0 or self.open_timeout_s <= 0:
            raise ValueError("timeouts must be positive")
        if self.api_key is not None and not self.api_key:
            raise ValueError("an API key must not be empty")

    def client_allowed(self, host: str) -> bool:
        """Whether a client at ``host`` (an IP address) may connect."""
        try:
            address = ipaddress.ip_address(host.split("%")[0])
        except ValueError:
            return False
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
            address = address.ipv4_mapped
        return any(address in network for network in self._networks)

    def api_key_matches(self, given: str | None) -> bool:
        """Whether ``given`` is the configured key (always true when none is configured)."""
        if self.api_key is None:
            return True
        return given is not None and hmac.compare_digest(given.encode(), self.api_key.encode())


class SingleController:
    """A ``RemoteBox`` that lets one session at a time hold remote control.

    Both servers share one; an ``open`` while another session holds it is refused
    before the backend is asked. Every other call is passed through (a box call with the
    station box it addresses, ``where``: ``remote_box``). One session holds the whole
    station: its boxes are not held one by one.

    Parameters
    ----------
    box : RemoteBox
        The box behind it.
    """

    def __init__(self, box):
        self.box = box
        self._lock = threading.Lock()
        self._released = threading.Condition(self._lock)
        self.holder: tuple[str, str] | None = None

    def open(self, client: str, session: str) -> None:
        """Take the slot, waiting up to :data:`HANDOVER_GRACE_S` for a holder's close."""
        with self._released:
            if not self._released.wait_for(lambda: self.holder is None, timeout=HANDOVER_GRACE_S):
                raise RemoteRefused(f"another remote session ({self.holder[1]} from {self.holder[0]}) "
                                    "holds control")
            self.box.open(client, session)
            self.holder = (client, session)

    def close(self) -> None:
        """Release control here, then in the box (its refusal is raised, the slot freed all the same)."""
        with self._released:
            holder, self.holder = self.holder, None
            try:
                if holder is not None:
                    self.box.close()
            finally:
                self._released.notify_all()

    def check(self, target, modes, **where) -> None:
        self.box.check(target, modes, **where)

    def step(self, target, modes, **where):
        return self.box.step(target, modes, **where)

    def measured(self, **where):
        return self.box.measured(**where)

    def stiffness(self, **where):
        return self.box.stiffness(**where)

    def hold(self, reason: str) -> None:
        self.box.hold(reason)

    def boxes(self) -> list[str]:
        return self.box.boxes()
