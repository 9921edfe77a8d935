"""``lbcb-om serve --clock virtual`` as a subprocess with the remote-access options under test.

:class:`RemoteServer` starts the backend on free loopback ports and a temporary
data folder, with the options a test gives (``--tls-cert``, ``--root-path``, ...),
and waits until its worker is connected; ``client(role)`` logs in over its URL.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ADMIN_PASSWORD = "remote-admin-pass-1234"
VIEWER = ("viewer", "viewer-pass-1234")
START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class RemoteServer:
    """One backend; ``url`` is where a client reaches it (the server itself, or a proxy in front).

    Attributes
    ----------
    data_dir : Path
    options : list of str
        Extra ``serve`` options.
    verify : ssl.SSLContext or bool
        What an HTTPS client trusts (a context with the test CA), as httpx's ``verify``.
    url : str or None
        The base URL clients use; None: ``http(s)://127.0.0.1:<port>``.
    """

    data_dir: Path
    options: list = field(default_factory=list)
    verify: object = True
    url: str | None = None
    port: int = field(default_factory=free_port)
    process: subprocess.Popen | None = None

    @property
    def direct_url(self) -> str:
        scheme = "https" if "--tls-cert" in self.options else "http"
        return f"{scheme}://127.0.0.1:{self.port}"

    @property
    def base(self) -> str:
        return self.url or self.direct_url

    def start(self) -> None:
        gateway = [] if "--gateway-port" in self.options else ["--no-gateway"]     # only when asked for
        command = [sys.executable, "-m", "backend.cli", "serve", "--clock", "virtual", *gateway,
                   "--data-dir", str(self.data_dir), "--port", str(self.port),
                   "--viser-port", str(free_port()), *self.options]
        env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=ADMIN_PASSWORD)
        log = open(self.log_path, "ab")     # noqa: SIM115 - the child keeps it
        self.process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        log.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"lbcb-om serve exited with {self.process.returncode}: {self.log_tail()}")
            try:
                health = httpx.get(f"{self.direct_url}/api/health", timeout=2, verify=self.verify).json()
                if health["worker"]["connected"]:
                    return
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            time.sleep(0.2)
        raise RuntimeError(f"lbcb-om serve was not ready within {START_TIMEOUT_S} s: {self.log_tail()}")

    @property
    def log_path(self) -> Path:
        return self.data_dir.parent / f"serve-{self.port}.log"

    def log_tail(self, lines: int = 30) -> str:
        path = self.log_path
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def login(self, username: str = "admin", password: str = ADMIN_PASSWORD) -> httpx.Response:
        response = httpx.post(f"{self.base}/api/auth/login", json={"username": username, "password": password},
                              timeout=15, verify=self.verify)
        response.raise_for_status()
        return response

    def client(self, username: str = "admin", password: str = ADMIN_PASSWORD) -> httpx.Client:
        """A client (use it in ``with``) with a Bearer token, at :attr:`base`."""
        token = self.login(username, password).json()["token"]
        return httpx.Client(base_url=self.base, timeout=15, verify=self.verify,
                            headers={"Authorization": f"Bearer {token}"})
