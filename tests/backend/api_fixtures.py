"""Helpers for the API tests: the whole backend (app, worker, plant) and its users.

:func:`running_app` runs ``create_app(Settings(...))`` with its lifespan, either
in a :class:`fastapi.testclient.TestClient` or under a real uvicorn server on a
free loopback port (for websocket clients that must behave like network
clients). Each data folder gives its own socket and shared-memory names. On the
way out it checks that the lifespan's shutdown left nothing behind: no process
naming this app's segments, no ``/dev/shm`` segment, no socket file. Anything
found is killed or unlinked, and then reported as a failure.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading
import time
from pathlib import Path

import httpx
from fastapi.testclient import TestClient
from starlette.routing import Mount

from backend.app import create_app
from backend.core.config import Settings
from control_worker.processes import pid_alive
import database_choice
from storage_fixtures import migrated

ADMIN_PASSWORD = "api-admin-password-1"
OPERATOR_PASSWORD = "api-operator-password-1"
VIEWER_PASSWORD = "api-viewer-password-1"
SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}     # a step takes about a second and a half
SHM_DIR = Path("/dev/shm")
NO_LOW_DISK_WARNING = {"low_disk_free_bytes": 0, "low_disk_free_fraction": 0.0}
USERS = {"operator1": ("operator", OPERATOR_PASSWORD), "operator2": ("operator", OPERATOR_PASSWORD),
         "viewer1": ("viewer", VIEWER_PASSWORD)}


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05, message: str = "condition"):
    """Poll ``predicate`` until truthy; its value, else AssertionError."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {message}")
        time.sleep(interval_s)


# ---- what a backend may leave behind ------------------------------------------------------------
def stray_pids(settings: Settings) -> list[int]:
    """Live processes whose command line names this app's shared memory (worker, plant)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(settings.shm_name.encode() in arg for arg in argv) and pid_alive(int(entry.name)):
            found.append(int(entry.name))
    return found


def segment_names(settings: Settings) -> list[str]:
    """The shared-memory segments this app's workers and plants create (a station's boxes B
    and C and its own block too)."""
    names = [settings.shm_name, f"{settings.shm_name}-plant", f"{settings.shm_name}-station"]
    for box in ("B", "C"):
        names += [f"{settings.shm_name}-{box}", f"{settings.shm_name}-{box}-plant"]
    return names


def _sockets(settings: Settings) -> list[str]:
    return [settings.socket_path] + [settings.socket_path.removesuffix(".sock") + f"-{box}.sock"
                                     for box in ("B", "C")]


def leftovers(settings: Settings) -> dict:
    return {"pids": stray_pids(settings),
            "segments": [n for n in segment_names(settings) if (SHM_DIR / n).exists()],
            "socket": any(os.path.exists(path) for path in _sockets(settings))}


def clean_up(settings: Settings) -> dict:
    """Wait a little for a clean exit, then kill and unlink whatever is left; what was found."""
    try:
        wait_until(lambda: not any(leftovers(settings).values()), 8.0, 0.1, "the backend's processes to go")
    except AssertionError:
        pass
    found = leftovers(settings)
    for pid in found["pids"]:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
            deadline = time.monotonic() + 3.0
            while pid_alive(pid) and time.monotonic() < deadline:
                time.sleep(0.02)
            if not pid_alive(pid):
                break
    for name in found["segments"]:
        with contextlib.suppress(FileNotFoundError):
            (SHM_DIR / name).unlink()
    if found["socket"]:
        for path in _sockets(settings):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
    return found


# ---- a uvicorn server in a thread --------------------------------------------------------------
class LiveServer:
    """``app`` served by uvicorn on 127.0.0.1 (a free port) from a background thread."""

    def __init__(self, app):
        import uvicorn

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True, name="api-test-uvicorn")

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self) -> None:
        self.thread.start()
        wait_until(lambda: self.server.started or not self.thread.is_alive(), 30.0, message="uvicorn to start")
        assert self.server.started, "uvicorn did not start (see the log above)"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30.0)
        assert not self.thread.is_alive(), "uvicorn did not stop within 30 s"
        self.sock.close()


# ---- the backend and its users ------------------------------------------------------------------
class Api:
    """An app under test: ``http`` (TestClient or httpx.Client), tokens and shortcuts.

    ``tokens`` has one session per user of :data:`USERS` plus ``admin``.
    Cookies are cleared after every login, so a request without a header is anonymous.
    """

    def __init__(self, app, settings: Settings, http, server: LiveServer | None = None):
        self.app, self.settings, self.http, self.server = app, settings, http, server
        self.tokens: dict[str, str] = {}
        self.passwords = {"admin": ADMIN_PASSWORD, **{name: pw for name, (_, pw) in USERS.items()}}

    # -- sessions --
    def login(self, username: str, password: str | None = None) -> str:
        response = self.http.post("/api/auth/login", json={
            "username": username, "password": password or self.passwords[username]})
        self.http.cookies.clear()
        assert response.status_code == 200, response.text
        return response.json()["token"]

    def h(self, who: str | None) -> dict:
        """Headers of ``who``'s session (None: anonymous)."""
        return {} if who is None else {"Authorization": f"Bearer {self.tokens[who]}"}

    # -- requests as someone --
    def get(self, path, who="admin", **kwargs):
        return self.http.get(path, headers=self.h(who), **kwargs)

    def post(self, path, who="admin", **kwargs):
        return self.http.post(path, headers=self.h(who), **kwargs)

    def put(self, path, who="admin", **kwargs):
        return self.http.put(path, headers=self.h(who), **kwargs)

    def patch(self, path, who="admin", **kwargs):
        return self.http.patch(path, headers=self.h(who), **kwargs)

    def request(self, method, path, who="admin", **kwargs):
        return self.http.request(method, path, headers=self.h(who), **kwargs)

    # -- the worker --
    def command(self, method: str, who="admin", expect: int | None = 200, **params):
        response = self.post(f"/api/commands/{method}", who, json=params)
        if expect is not None:
            assert response.status_code == expect, f"{method} {params}: {response.status_code} {response.text}"
        return response

    def status(self, who="admin") -> dict:
        return self.command("status", who).json()["result"]

    def wait_status(self, predicate, timeout_s: float = 20.0, message: str = "status") -> dict:
        last: dict = {}

        def check():
            nonlocal last
            last = self.status()
            return last if predicate(last) else None

        try:
            return wait_until(check, timeout_s, 0.05, message)
        except AssertionError as exc:
            raise AssertionError(f"{exc}; last status: {last}") from None

    def give_control(self, who: str) -> None:
        """Make ``who`` the holder of control, whoever held it."""
        if self.get("/api/control").json()["holder"] == who:
            return
        assert self.post("/api/control/claim", "admin",
                         params={"force": "true", "reason": "test set-up"}).status_code == 200
        if who != "admin":
            assert self.post("/api/control/release", "admin").status_code == 200
            response = self.post("/api/control/claim", who)
            assert response.status_code == 200, response.text

    def nobody_in_control(self) -> None:
        holder = self.get("/api/control").json()["holder"]
        if holder is not None:
            self.give_control("admin")
            assert self.post("/api/control/release", "admin").status_code == 200

    def ready(self, who: str = "admin") -> dict:
        """Control to ``who``, no fault, nothing running, balanced, pressure high (the safe start)."""
        self.give_control(who)
        state = self.status()
        if state["phase"] not in ("idle", "e-stop", "fault", "stopped"):
            self.command("cancel", who)
            state = self.wait_status(lambda s: s["phase"] in ("idle", "e-stop", "fault", "stopped"), 10.0,
                                     "the worker to stop moving")
        if state["fault"] or state["phase"] != "idle":
            self.command("pressure", who, state="off")
            self.command("fault_reset", who)
            state = self.status()
        if state["balanced"] and state["pressure"] == "high":
            return state
        if state["pressure"] != "off":
            self.command("pressure", who, state="off")      # clears the balance
        self.command("auto_balance", who)
        self.wait_status(lambda s: s["phase"] != "balancing" and s["balanced"], 30.0, "auto-balance")
        self.command("pressure", who, state="low")
        self.command("pressure", who, state="high")
        return self.status()

    def step(self, target, who: str = "admin", settings: dict | None = SHORT, timeout_s: float = 20.0) -> dict:
        """One ramp-hold step; waits until the worker is idle again and its journal acknowledged."""
        params = {"target": list(target)}
        if settings is not None:
            params["settings"] = settings
        journaled = self.status()["journal"]["last_seq"]
        started = self.command("step", who, **params).json()["result"]
        assert started["started"] == "step", started
        # the journal append (and so the store) follows the step's end on the worker's writer thread
        return self.wait_status(lambda s: s["phase"] == "idle" and s["journal"]["last_seq"] > journaled
                                and s["journal"]["acked_seq"] == s["journal"]["last_seq"], timeout_s,
                                "the step to end and be stored")

    def open_run(self) -> dict | None:
        runs = self.get("/api/runs").json()
        return next((r for r in runs if r["stopped_at"] is None), None)

    def close_runs(self) -> None:
        """Stop the open run, as the holder of control (the admin if nobody holds it)."""
        if self.open_run() is not None:
            holder = self.get("/api/control").json()["holder"]
            if holder not in self.tokens:
                self.give_control("admin")
                holder = "admin"
            assert self.post("/api/runs/stop", holder, json={"exit_status": "success"}).status_code == 200


def _create_users(api: Api, existing_ok: bool = False) -> None:
    api.tokens["admin"] = api.login("admin", ADMIN_PASSWORD)
    for username, (role, password) in USERS.items():
        if not existing_ok:
            response = api.post("/api/users", json={"username": username, "password": password, "role": role})
            assert response.status_code == 201, response.text
        api.tokens[username] = api.login(username, password)


@contextlib.contextmanager
def running_app(data_dir: Path, live: bool = False, shared_database: bool = False, **settings_overrides):
    """The backend with its worker and plant; yields an :class:`Api` with users made.

    The worker runs on the virtual clock unless ``worker_clock="realtime"`` is given:
    idle, a real-time worker and its plant take half a core spinning on their periods.

    ``live=True`` serves it with uvicorn (``api.server``) and talks HTTP through httpx;
    otherwise a TestClient runs the lifespan in-process. ``shared_database=True`` with a
    ``database`` given: another station made the users there already.
    """
    # Health is "ok" whatever the disk of the machine running the tests has free
    # (the low-disk warning has tests of its own).
    settings_overrides = {**NO_LOW_DISK_WARNING, "worker_clock": "virtual", **settings_overrides}
    if database_choice.ENGINE == "postgresql" and "database" not in settings_overrides:
        settings_overrides["database"] = migrated(data_dir / "unused.sqlite3")
    settings = Settings(data_dir=data_dir, admin_password=ADMIN_PASSWORD, **settings_overrides)
    before = clean_up(settings)                      # a previous crashed run of the same folder
    assert not any(before.values()), f"left over before the start: {before}"
    app = create_app(settings)
    try:
        with contextlib.ExitStack() as stack:
            if live:
                server = LiveServer(app)
                server.start()
                stack.callback(server.stop)
                http = stack.enter_context(httpx.Client(base_url=server.base_url, timeout=30.0))
            else:
                server = None
                http = stack.enter_context(TestClient(app))
            api = Api(app, settings, http, server)
            wait_until(lambda: http.get("/api/health").json()["worker"]["connected"], 30.0,
                       message="the worker to connect")
            _create_users(api, existing_ok=shared_database)
            yield api
    finally:
        found = clean_up(settings)
        assert not any(found.values()), f"the lifespan shutdown left these behind (now cleaned up): {found}"


# ---- the route table ------------------------------------------------------------------------------
def app_routes(app) -> list[tuple[str, str, object]]:
    """Every ``(method, path, route)`` the app serves; ``method`` is ``"WEBSOCKET"`` for websockets.

    Walks included routers too (FastAPI >= 0.16x keeps them as ``_IncludedRouter``
    entries in ``app.routes`` instead of copying their routes).
    """
    found: list[tuple[str, str, object]] = []

    def walk(routes, prefix: str) -> None:
        for route in routes:
            original = getattr(route, "original_router", None)
            if original is not None:
                context = getattr(route, "include_context", None)
                walk(original.routes, prefix + (getattr(context, "prefix", "") or ""))
                continue
            if isinstance(route, Mount):        # the dashboard's static folders (backend.api.routes.frontend)
                continue
            path = prefix + route.path
            methods = getattr(route, "methods", None)
            if methods is None:
                found.append(("WEBSOCKET", path, route))
            else:
                found.extend((method, path, route) for method in sorted(methods - {"HEAD"}))

    walk(app.routes, "")
    return found


def depends_on(route, function) -> bool:
    """Whether ``function`` is anywhere in the route's dependency tree."""
    pending = list(getattr(getattr(route, "dependant", None), "dependencies", []))
    while pending:
        dependant = pending.pop()
        if dependant.call is function:
            return True
        pending.extend(dependant.dependencies)
    return False
