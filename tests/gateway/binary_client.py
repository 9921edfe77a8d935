"""A minimal binary-protocol client for the gateway tests (DESIGN §7B)."""

from __future__ import annotations

import socket
import struct
import time

import numpy as np

#: OpenSees genericClient's header for a two-DOF element (DESIGN §10): [N,N,N,0,1, 0,0,0,N,0, dataSize].
GENERIC_CLIENT_HEADER = (2, 2, 2, 0, 1, 0, 0, 0, 2, 0, 256)


class BinaryClient:
    """Speak the binary protocol to ``port`` on loopback.

    Parameters
    ----------
    port : int
        The gateway's binary port.
    header : sequence of int
        The 11-int32 size header sent on connecting (None: send nothing yet).
    """

    def __init__(self, port: int, header=GENERIC_CLIENT_HEADER, timeout_s: float = 10.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.data_size = header[-1] if header is not None else 0
        if header is not None:
            self.sock.sendall(struct.pack("<11i", *header))

    def send(self, action: float, *values: float) -> None:
        """One message: the action in slot 0, ``values`` from slot 1, zeros after."""
        message = np.zeros(self.data_size)
        message[0] = action
        message[1:1 + len(values)] = values
        self.sock.sendall(message.astype("<f8").tobytes())

    def ask(self, action: float, *values: float) -> np.ndarray:
        """Send a message and read its reply of ``dataSize`` float64."""
        self.send(action, *values)
        return self.reply()

    def reply(self) -> np.ndarray:
        """Read one reply of ``dataSize`` float64."""
        size = 8 * self.data_size
        chunks = bytearray()
        while len(chunks) < size:
            chunk = self.sock.recv(size - len(chunks))
            if not chunk:
                raise ConnectionError("the gateway closed the connection")
            chunks += chunk
        return np.frombuffer(bytes(chunks), dtype="<f8")

    def closed_by_server(self, timeout_s: float = 5.0) -> bool:
        """Whether the gateway closes this connection within ``timeout_s``."""
        self.sock.settimeout(timeout_s)
        try:
            while True:
                if not self.sock.recv(65536):
                    return True
        except (ConnectionResetError, BrokenPipeError):
            return True
        except TimeoutError:
            return False

    def refused(self, timeout_s: float = 5.0) -> bool:
        """Whether the gateway treats this connection as refused: a request answered with
        ``dataSize`` NaN (after any replies already on their way), and DIE closes it."""
        self.sock.settimeout(timeout_s)
        try:
            reply = self.ask(10)
            while not np.all(np.isnan(reply)):
                reply = self.reply()
        except (ConnectionError, TimeoutError):
            return False
        self.send(99)
        return self.closed_by_server(timeout_s)

    def close(self) -> None:
        self.sock.close()


def wait_until(predicate, timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passes; return its last value."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())
