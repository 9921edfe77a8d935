"""A client of the worker's command channel (for the backend and for tests).

``call`` sends a request and waits for its response; pushed events collect in
``events`` (a queue) in arrival order.
"""

from __future__ import annotations

import itertools
import json
import queue
import socket
import threading
import time
from collections.abc import Callable


class WorkerError(RuntimeError):
    """The worker refused a command: ``code`` says why."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class WorkerClient:
    def __init__(self, path: str, connect_timeout_s: float = 10.0):
        deadline = time.monotonic() + connect_timeout_s
        while True:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                self.sock.connect(path)
                break
            except OSError:
                self.sock.close()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.events: queue.Queue[dict] = queue.Queue()
        self._ids = itertools.count(1)
        self._waiting: dict[int, queue.Queue] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()     # one whole line at a time, whatever the thread
        self.connected = True
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        buffer = b""
        try:
            while chunk := self.sock.recv(65536):
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    message = json.loads(line)          # not JSON: a broken link, below
                    if "event" in message:
                        self.events.put(message)
                        continue
                    with self._lock:
                        waiter = self._waiting.pop(message.get("id"), None)
                    if waiter is not None:
                        waiter.put(message)
        except (OSError, ValueError, TypeError, AttributeError):     # not a JSON object: broken
            pass
        with self._lock:                 # disconnected before the socket closes: a request
            self.connected = False       # in between would write to a closed descriptor
            for waiter in self._waiting.values():
                waiter.put({"error": {"code": "disconnected", "message": "the worker went away"}})
        self.close()

    def call(self, method: str, timeout_s: float = 10.0, **params):
        return self.request(method, params, timeout_s)

    def request(self, method: str, params: dict, timeout_s: float = 10.0,
                while_waiting: Callable[[], None] | None = None):
        """Send ``method`` with ``params`` (any names) and wait for the result; ``while_waiting``,
        if given, is called once the request is out, before the wait (work that must not delay
        the request but may overlap the worker's answer; it must not raise)."""
        request_id = next(self._ids)
        waiter: queue.Queue = queue.Queue(1)
        with self._lock:
            if not self.connected:
                raise WorkerError("disconnected", "the worker went away")
            self._waiting[request_id] = waiter
        line = json.dumps({"id": request_id, "method": method, "params": params}) + "\n"
        try:
            with self._send_lock:
                self.sock.sendall(line.encode())
            if while_waiting is not None:
                while_waiting()
            response = waiter.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"no answer to {method} within {timeout_s} s") from None
        except OSError as exc:           # the link broke (or was closed) under the write
            raise WorkerError("disconnected", f"the worker went away ({exc})") from None
        finally:
            with self._lock:
                self._waiting.pop(request_id, None)
        if "error" in response:
            raise WorkerError(response["error"]["code"], response["error"]["message"])
        return response["result"]

    def wait_for(self, event: str, timeout_s: float = 30.0, predicate=None) -> dict:
        """The next pushed event named ``event``; other events before it are discarded."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no {event!r} event within {timeout_s} s")
            try:
                message = self.events.get(timeout=remaining)
            except queue.Empty:
                continue
            if message["event"] == event and (predicate is None or predicate(message["data"])):
                return message["data"]

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
