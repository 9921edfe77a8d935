"""The ``dashboard`` benchmark for ``lbcb-om bench``: the browser dashboard in headless
Chromium (Debian's ``/usr/bin/chromium``) against a real ``lbcb-om serve --clock virtual``
on loopback, the box moving under the function generator.

- ``page_load_ms``: from pressing "Log in" on the login screen to a usable monitoring
  page (its waveform drawn with the server's history), median of ``loads`` fresh logins.
- ``chart_updates_per_s``: redraws per second of the slowest of the monitoring page's
  charts (two waveforms of 6 traces × 400 points and the X–Y plot) with telemetry at
  20 Hz, over ``seconds``; the target is ≥ 19 (one redraw per sample).
- ``reconnect_s``: the backend stopped and started again on the same port and data
  folder; from the moment it answers ``/api/health`` again to new values on the open
  page, which reconnected by itself (no reload). ``backend_restart_s`` is the
  restart itself (stop to healthy), which the page cannot shorten.

The figures are evidence only if what they claim happened (:func:`check_dashboard`):
every login reached a drawn monitoring page; the page received telemetry at
``SAMPLES_FLOOR`` of its rate at least and every chart was redrawn in the window;
after the restart the same page (not reloaded) showed new values. Otherwise
:class:`BenchmarkConditionNotMet` is raised with the reason and the figures.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

import httpx

from control_worker.benchmark_conditions import BenchmarkConditionNotMet, require

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
PASSWORD = "bench-admin-password"
START_TIMEOUT_S = 90.0
READY_TIMEOUT_MS = 30_000
TELEMETRY_RATE_HZ = 20          # the monitoring page's default rate
CHARTS = ("#monitor-actuator-chart", "#monitor-cartesian-chart", "#monitor-xy-chart")
# The page must receive at least this fraction of TELEMETRY_RATE_HZ over the window.
# chart_updates_per_s is judged against one redraw per sample (19 of 20): with the page fed
# at less than half its rate, a low figure would be the telemetry's, not the charts'. The
# monitoring page's socket is the admin's, served before viewers, so on a working server it
# gets its whole rate.
SAMPLES_FLOOR = 0.5
REDRAWS_FLOOR = 1               # redraws of every chart in the window: it was on the page and updated
NO_RELOAD_MARK = "__lbcbBenchNoReload"   # set on the page before the restart; a reload loses it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Serve:
    """``lbcb-om serve --clock virtual`` on one loopback port and data folder, restartable."""

    def __init__(self, data_dir: Path):
        self.data_dir = data_dir
        self.port = _free_port()
        self.extra_ports = [_free_port() for _ in range(3)]
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        viser, gateway, openfresco = self.extra_ports
        command = [sys.executable, "-m", "backend.cli", "serve", "--clock", "virtual", "--data-dir",
                   str(self.data_dir), "--port", str(self.port), "--viser-port", str(viser),
                   "--gateway-port", str(gateway), "--openfresco-port", str(openfresco)]
        self.process = subprocess.Popen(command, env=dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD),
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                        start_new_session=True)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.healthy():
            if self.process.poll() is not None:
                raise RuntimeError(f"lbcb-om serve exited with {self.process.returncode}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"lbcb-om serve was not ready within {START_TIMEOUT_S} s")
            time.sleep(0.05)

    def healthy(self) -> bool:
        try:
            return bool(httpx.get(f"{self.url}/api/health", timeout=2).json()["worker"]["connected"])
        except (httpx.HTTPError, ValueError, KeyError):
            return False

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()

    def client(self) -> httpx.Client:
        token = httpx.post(f"{self.url}/api/auth/login", json={"username": "admin", "password": PASSWORD},
                           timeout=15).json()["token"]
        return httpx.Client(base_url=self.url, timeout=15, headers={"Authorization": f"Bearer {token}"})


def _move(server: _Serve) -> None:
    """The safe start, then a slow lateral sine that outlasts the benchmark."""
    with server.client() as client:
        def command(method: str, **params):
            response = client.post(f"/api/commands/{method}", json=params)
            response.raise_for_status()
            return response.json()["result"]

        client.post("/api/control/claim").raise_for_status()
        command("auto_balance")
        deadline = time.monotonic() + 60
        while not command("status")["balanced"]:
            if time.monotonic() > deadline:
                raise TimeoutError("auto-balance did not finish")
            time.sleep(0.1)
        command("pressure", state="low")
        command("pressure", state="high")
        command("function", shape="sine", space="cartesian", amplitude=[0.002, 0, 0, 0, 0, 0],
                frequency_hz=0.05, cycles=10_000)


def _draws(page) -> list[int | None]:
    """Each chart's redraws so far; None for a chart that is not on the page."""
    return page.evaluate("(selectors) => selectors.map((s) => { const e = document.querySelector(s);"
                         " return e ? Number(e.dataset.draws || 0) : null; })", list(CHARTS))


def _samples(page) -> int:
    return page.evaluate("() => Number(document.querySelector('.monitor-page').dataset.samples || 0)")


def _login_and_wait(browser, url: str) -> tuple[float, object, object]:
    """Log in from the login screen; (ms to a drawn, seeded monitoring page, context, page)."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.goto(f"{url}/#/monitor")
    page.wait_for_selector("#login-username", timeout=READY_TIMEOUT_MS)
    page.fill("#login-username", "admin")
    page.fill("#login-password", PASSWORD)
    start = time.perf_counter()
    page.click("#login-submit")
    page.wait_for_function("() => Number(document.querySelector('#monitor-actuator-chart')?.dataset.points) > 0",
                           timeout=READY_TIMEOUT_MS, polling="raf")
    return (time.perf_counter() - start) * 1e3, context, page


def check_dashboard(figures: dict, seconds: float) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless the page received
    ``SAMPLES_FLOOR`` of its telemetry rate, every chart was redrawn at least ``REDRAWS_FLOOR``
    times in the ``seconds`` window, and the page reconnected by itself after the restart."""
    floor = round(SAMPLES_FLOOR * TELEMETRY_RATE_HZ, 1)
    shortfalls = [f"the page received {figures['samples_per_s']} samples/s, fewer than {floor} "
                  f"({SAMPLES_FLOOR:g} of {TELEMETRY_RATE_HZ} Hz)" if not figures["samples_per_s"] >= floor else ""]
    for selector, redraws in zip(CHARTS, figures["chart_redraws_each"], strict=True):
        if redraws is None:
            shortfalls.append(f"{selector} was not on the page")
        elif redraws < REDRAWS_FLOOR:
            shortfalls.append(f"{selector} was redrawn {redraws} times in {seconds:g} s")
    if not figures["reconnected"]:
        shortfalls.append(f"after the restart the page showed no new values within {READY_TIMEOUT_MS / 1e3:g} s")
    if figures["page_reloaded"]:
        shortfalls.append("the page was reloaded: it did not reconnect by itself")
    require(shortfalls, "the dashboard's figures are no evidence", figures)


def dashboard(seconds: float = 10.0, loads: int = 3) -> dict:
    """The figures in the module docstring; ``seconds`` of chart updates counted."""
    if not CHROMIUM.exists():
        raise RuntimeError(f"{CHROMIUM} is missing (apt install chromium fonts-liberation)")
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="lbcb-bench-dashboard-"))
    server = _Serve(tmp / "data")
    figures: dict = {"telemetry_rate_hz": TELEMETRY_RATE_HZ}

    def login(browser):
        try:
            return _login_and_wait(browser, server.url)
        except PlaywrightTimeout as exc:
            raise BenchmarkConditionNotMet(
                f"login {len(load_ms) + 1} of {loads} did not reach a drawn monitoring page within "
                f"{READY_TIMEOUT_MS / 1e3:g} s: the page did not load", figures) from exc

    try:
        server.start()
        _move(server)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                load_ms: list[float] = []
                for _ in range(loads - 1):
                    elapsed, context, _page = login(browser)
                    load_ms.append(elapsed)
                    context.close()
                elapsed, context, page = login(browser)
                load_ms.append(elapsed)
                figures.update(page_load_ms=round(median(load_ms), 1), page_load_ms_max=round(max(load_ms), 1))

                time.sleep(1.0)                         # past the history's first draws
                before, samples_before, t0 = _draws(page), _samples(page), time.perf_counter()
                time.sleep(seconds)
                after, samples_after, t1 = _draws(page), _samples(page), time.perf_counter()
                redraws = [None if a is None or b is None else a - b for a, b in zip(after, before, strict=True)]
                rates = [0.0 if r is None else r / (t1 - t0) for r in redraws]
                figures.update(chart_updates_per_s=round(min(rates), 1),
                               samples_per_s=round((samples_after - samples_before) / (t1 - t0), 1),
                               chart_updates_per_s_each=[round(r, 1) for r in rates],
                               chart_redraws_each=redraws)

                page.evaluate(f"() => {{ window.{NO_RELOAD_MARK} = true; }}")
                stopped = time.perf_counter()
                server.stop()
                server.start()
                ready = time.perf_counter()
                drawn = _draws(page)[0] or 0
                # the history draws once, then each sample: two more draws are live values
                try:
                    page.wait_for_function(f"() => Number(document.querySelector('{CHARTS[0]}')?.dataset.draws)"
                                           f" >= {drawn + 2}", timeout=READY_TIMEOUT_MS, polling="raf")
                    live, reconnected = time.perf_counter(), True
                except PlaywrightError:                 # timed out, or the page navigated away
                    live, reconnected = float("nan"), False
                reloaded = not page.evaluate(f"() => window.{NO_RELOAD_MARK} === true")
                figures.update(reconnect_s=round(live - ready, 2), backend_restart_s=round(ready - stopped, 2),
                               reconnected=reconnected, page_reloaded=reloaded)
                context.close()
            finally:
                browser.close()
    finally:
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    figures = {key: figures[key] for key in (
        "chart_updates_per_s", "page_load_ms", "reconnect_s", "backend_restart_s", "telemetry_rate_hz",
        "samples_per_s", "page_load_ms_max", "chart_updates_per_s_each", "chart_redraws_each",
        "reconnected", "page_reloaded")}
    check_dashboard(figures, seconds)
    return figures
