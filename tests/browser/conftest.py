"""Browser-test fixtures: a real ``lbcb-om serve --clock virtual`` and Debian's Chromium.

- ``server`` (session): the backend as a subprocess on free loopback ports with a
  temporary data folder and three users, one per role (see :data:`CREDENTIALS`);
  ``server.restart()`` stops it and starts it again on the same port and data folder.
  It is stopped after the last browser test (not at the session's end: its idle
  worker took ~15 % of a core through the rest of the suite); a browser test run
  after that starts it again.
- ``browser`` (module): headless Chromium from ``/usr/bin/chromium``; the tests skip
  with the reason when it is missing (``LBCB_OM_REQUIRE_ALL=1`` makes that a failure).
- ``page_as(role, route="#/monitor")``: a new 1280×800 context and page, logged in as
  ``role`` through ``POST /api/auth/login`` (the session cookie lands in the context),
  opened at ``route`` and returned once the shell shows the user
  (``<body data-user="...">``). Its contexts are closed after the test.
- A module that needs a server of its own (a restart, a fresh database, two operators'
  control handover) starts one with ``served()`` and opens pages with ``page_opener``;
  ``tests/conftest.py`` then runs it as its own group, beside the shared server's tests.

Mark browser tests ``@pytest.mark.browser``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
VIEWPORT = {"width": 1280, "height": 800}
CREDENTIALS = {
    "admin": ("admin", "admin-pass-1234"),
    "operator": ("operator", "operator-pass-1234"),
    "viewer": ("viewer", "viewer-pass-1234"),
}
START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 30.0
READY_TIMEOUT_MS = 20_000
_SHARED: list[Server] = []     # the session's shared server, once started


def pytest_configure(config):
    config.addinivalue_line("markers", "browser: drives the dashboard in headless Chromium")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class Server:
    """One ``lbcb-om serve --clock virtual`` on loopback (see the module docstring).

    Attributes
    ----------
    url : str
        The base URL, ``http://127.0.0.1:<port>`` (no trailing slash).
    credentials : dict
        ``role -> (username, password)``.
    data_dir : Path
        Its data folder (kept across :meth:`restart`).
    """

    data_dir: Path
    port: int = field(default_factory=_free_port)
    ports: dict = field(default_factory=lambda: {name: _free_port() for name in
                                                 ("--viser-port", "--gateway-port", "--openfresco-port")})
    credentials: dict = field(default_factory=lambda: dict(CREDENTIALS))
    process: subprocess.Popen | None = None
    extra_args: tuple[str, ...] = ()        # more of serve's options (a lab's database, ...)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        """Start the backend and wait until its worker is connected."""
        command = [sys.executable, "-m", "backend.cli", "serve", "--clock", "virtual",
                   "--data-dir", str(self.data_dir), "--port", str(self.port)]
        for option, port in self.ports.items():
            command += [option, str(port)]
        command += list(self.extra_args)
        env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=CREDENTIALS["admin"][1])
        log = open(self.data_dir.parent / "serve.log", "ab")   # noqa: SIM115 - the child keeps it
        self.process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        log.close()
        self._wait_ready()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"lbcb-om serve exited with {self.process.returncode}: {self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=2).json()["worker"]["connected"]:
                    return
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            time.sleep(0.2)
        raise RuntimeError(f"lbcb-om serve was not ready within {START_TIMEOUT_S} s: {self.log_tail()}")

    def log_tail(self, lines: int = 30) -> str:
        """The last lines the server printed."""
        path = self.data_dir.parent / "serve.log"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self) -> None:
        """SIGTERM and wait (SIGKILL after :data:`STOP_TIMEOUT_S`)."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def restart(self) -> None:
        """Stop the backend and start it again on the same port and data folder."""
        self.stop()
        self.start()

    def client(self, role: str = "admin") -> httpx.Client:
        """An HTTP client (use it in ``with``) logged in as ``role`` with a Bearer token."""
        username, password = self.credentials[role]
        response = httpx.post(f"{self.url}/api/auth/login", json={"username": username, "password": password},
                              timeout=15)
        response.raise_for_status()
        return httpx.Client(base_url=self.url, timeout=15,
                            headers={"Authorization": f"Bearer {response.json()['token']}"})

    def create_users(self) -> None:
        """The operator and the viewer (the admin is created on first start)."""
        with self.client("admin") as admin:
            for role in ("operator", "viewer"):
                username, password = self.credentials[role]
                response = admin.post("/api/users", json={"username": username, "password": password,
                                                          "role": role})
                if response.status_code != 409:
                    response.raise_for_status()


@contextlib.contextmanager
def served(prefix: str = "lbcb-browser-", extra_args: tuple[str, ...] = ()):
    """A started :class:`Server` with its users (and ``extra_args`` for serve), in a folder of
    its own removed afterwards."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    instance = Server(data_dir=tmp / "data", extra_args=tuple(extra_args))
    try:
        instance.start()
        instance.create_users()
        yield instance
    finally:
        instance.stop()
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="session")
def server():
    with served() as instance:
        _SHARED.append(instance)
        yield instance


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item, nextitem):
    """After the last browser test (its fixtures torn down), stop the shared server."""
    if _SHARED and (nextitem is None or "server" not in getattr(nextitem, "fixturenames", ())):
        _SHARED[0].stop()


@pytest.fixture(scope="module")
def browser():
    """Overrides pytest-playwright's: Debian's Chromium (Playwright cannot download its own here).

    Per module, with its own Playwright: sync Playwright keeps an asyncio loop running
    in the main thread until it stops, which would break every later test that runs
    ``asyncio.run`` (the gateway's, the backend's) if it lived for the session.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt install chromium fonts-liberation)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield instance
        instance.close()


@pytest.fixture(autouse=True)
def _box_released(request):
    """Each browser test starts with the shared server's box at rest, fault-free and
    with nobody in control, whatever the test before it left."""
    if "server" in request.fixturenames:
        from box_motion import release_the_box

        shared = request.getfixturevalue("server")
        if not shared.running:
            shared.start()
        with shared.client("admin") as admin:
            release_the_box(admin)
    yield


@contextlib.contextmanager
def page_opener(browser, instance: Server):
    """``open_page(role, route="#/monitor", viewport=None)`` → a logged-in Playwright page
    on ``instance``, each in a context of its own, closed on leaving.

    The shared server's tests use :func:`page_as`; a module with a server of its own
    (``with served() as instance``) uses this on it."""
    contexts = []

    def open_page(role: str, route: str = "#/monitor", viewport: dict | None = None):
        username, password = instance.credentials[role]
        context = browser.new_context(viewport=viewport or VIEWPORT)
        contexts.append(context)
        response = context.request.post(f"{instance.url}/api/auth/login",
                                        data={"username": username, "password": password})
        assert response.ok, f"login as {role} failed: {response.status} {response.text()}"
        page = context.new_page()
        page.goto(f"{instance.url}/{route}")
        page.wait_for_selector(f'body[data-user="{username}"]', state="attached", timeout=READY_TIMEOUT_MS)
        return page

    try:
        yield open_page
    finally:
        for context in contexts:
            context.close()


@pytest.fixture
def page_as(browser, server):
    """``page_as(role, route="#/monitor", viewport=None)`` → a logged-in Playwright page."""
    with page_opener(browser, server) as open_page:
        yield open_page
