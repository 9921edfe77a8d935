"""Screenshots of every dashboard page at 1280×800 and 820×1180 (tablet).

Writes ``docs/screenshots/<page>-1280x800.png`` and ``<page>-820x1180.png`` for
login, monitor, control, hybrid, settings, archive, view3d, invitations, users and station
(full-page captures at that viewport width, so anything cut off or overlapping below the
fold shows too).

Without ``--url`` it starts its own ``lbcb-om serve --clock virtual`` (as the browser
tests do: temporary data folder, a user per role), brings the box to high pressure and
records a short run of steps and a short hybrid run, so the monitor, archive and hybrid
pages show data; for the station page a second server runs a station of two boxes
(``tests/browser/test_station.py``'s), both at high pressure, and the page sends a station
step, so its result shows. With ``--url`` it logs in to that server as
``--username``/``--password`` and only looks (the station page as that server's station is).
``--pages`` captures some pages only.

    .venv/bin/python tools/screenshots.py
    .venv/bin/python tools/screenshots.py --pages station
    .venv/bin/python tools/screenshots.py --url http://127.0.0.1:8000 --username admin --password ...
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "browser"))

from box_motion import command, measure_stiffness, ready_to_move, step_to, wait_status  # noqa: E402 - the browser tests' helpers
from conftest import CHROMIUM, CHROMIUM_ARGS, CREDENTIALS, Server  # noqa: E402
from test_station import pressure_high, station_served  # noqa: E402 - the two-box station of the browser tests

VIEWPORTS = ({"width": 1280, "height": 800}, {"width": 820, "height": 1180})
PAGES = ("monitor", "control", "hybrid", "settings", "archive", "view3d", "invitations", "users")
STATION_PAGE = "station"                       # captured on a station of two boxes
# The station step the page sends at each viewport (mm): within the rc pier's loads in the limits.
STATION_TARGETS_MM = ({"A": ("x", 1.0), "B": ("y", -0.5)}, {"A": ("x", 0.5), "B": ("y", -0.25)})
STATION_STEP_TIMEOUT_MS = 300_000              # both boxes ramp and hold (a loaded machine's virtual clock is slow)
HYBRID_DEMO = "skew-bridge"                   # the shipped example the hybrid page shows (§8.3)
HYBRID_DEMO_STEPS = 400                       # 4 s of its record: the strong motion begins
SETTLE_S = {"monitor": 6.0, "view3d": 8.0}     # live charts (3 sine cycles) and the 3D scene's fade-in
DEFAULT_SETTLE_S = 1.5
READY_TIMEOUT_MS = 20_000


def record_demo_run(server: Server) -> None:
    """A closed run of a few lateral steps, the stiffness probe, and a mixed step (1.5 kN axial
    compression in load control, so the monitor has a stiffness Jacobian), for the archive and the monitor."""
    with server.client("admin") as admin:
        ready_to_move(admin)
        run = admin.post("/api/runs", json={"specimen_name": "screenshot demo",
                                            "specimen_notes": "tools/screenshots.py"})
        run.raise_for_status()
        for x in (0.5e-3, 1.0e-3, -0.5e-3, -1.0e-3, 0.0):
            step_to(admin, [x, 0, 0, 0, 0, 0])
        measure_stiffness(admin)                          # the mixed step's first K, as a lab gets it
        step_to(admin, [0.5e-3, 0, 1500.0, 0, 0, 0], load_axes=("z",))
        time.sleep(1.0)                                   # the last step stored
        admin.post("/api/runs/stop", json={"exit_status": "success"})


def record_demo_hybrid_run(server: Server) -> None:
    """The first seconds of a shipped hybrid example (its simulated site: no box needed), run
    to the end, for the hybrid page's plots."""
    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        example = {e["name"]: e["model"] for e in admin.get("/api/hybrid/examples").json()}[HYBRID_DEMO]
        example["integrator"]["steps"] = HYBRID_DEMO_STEPS
        example["continuous"] = {"time_scale": 10.0}      # continuous: the page plots its error indicators
        run = admin.post("/api/hybrid/runs", json={"model": example})
        run.raise_for_status()
        run_id = run.json()["id"]
        admin.post(f"/api/hybrid/runs/{run_id}/start").raise_for_status()
        deadline = time.monotonic() + 120
        while admin.get(f"/api/hybrid/runs/{run_id}").json()["status"] == "running":
            if time.monotonic() > deadline:
                raise SystemExit(f"the demo hybrid run {run_id} did not finish within 120 s")
            time.sleep(0.5)


def start_cycling(server: Server) -> None:
    """A lateral sine (±2 mm in x, 0.5 Hz, 200 cycles: the virtual clock runs faster than
    the wall clock, so it outlasts the capture), so the monitor shows moving waveforms and
    a force–displacement loop."""
    with server.client("admin") as admin:
        command(admin, "cancel")
        wait_status(admin, lambda s: s["phase"] == "idle")
        command(admin, "function", shape="sine", space="cartesian", amplitude=[2e-3, 0, 0, 0, 0, 0],
                frequency_hz=0.5, cycles=200)


def capture(browser, url: str, username: str, password: str, out: Path, before_monitor=None,
            pages=PAGES) -> list[Path]:
    """Every page of ``pages`` (and the login) at every viewport (``before_monitor()`` called
    before each monitor capture, if given); the files written."""
    written = []
    for viewport in VIEWPORTS:
        size = f"{viewport['width']}x{viewport['height']}"
        context = browser.new_context(viewport=viewport)
        page = context.new_page()
        page.goto(f"{url}/")
        page.wait_for_selector("#login:not([hidden]) input", timeout=READY_TIMEOUT_MS)
        written.append(out / f"login-{size}.png")
        page.screenshot(path=written[-1], full_page=True)
        log_in(context, page, url, username, password)
        for name in pages:
            if name == "monitor" and before_monitor is not None:
                before_monitor()
            page.goto(f"{url}/#/{name}")
            page.wait_for_selector(f'body[data-user="{username}"]', state="attached", timeout=READY_TIMEOUT_MS)
            if name == "archive":       # the demo run: its steps, events and continuous data
                opener = page.locator("tr", has_text="screenshot demo").locator("button.open-run").first
                opener.wait_for(timeout=READY_TIMEOUT_MS)
                opener.click()
            if name == "hybrid":        # the newest run, finished: its plots
                opener = page.locator("button.hybrid-open-run").first
                opener.wait_for(timeout=READY_TIMEOUT_MS)
                opener.click()
                page.wait_for_selector("#hybrid-history[data-points]", timeout=READY_TIMEOUT_MS)
            if name == "view3d":        # viser's panel: its scene has come through the proxy
                page.frame_locator("#view3d-frame").get_by_text("Colour by").first.wait_for(timeout=90_000)
            time.sleep(SETTLE_S.get(name, DEFAULT_SETTLE_S))
            written.append(out / f"{name}-{size}.png")
            page.screenshot(path=written[-1], full_page=True)
        context.close()
    return written


def log_in(context, page, url: str, username: str, password: str) -> None:
    response = context.request.post(f"{url}/api/auth/login", data={"username": username, "password": password})
    if not response.ok:
        raise SystemExit(f"login as {username} failed: {response.status} {response.text()}")
    page.reload()                   # the session cookie is set: the shell enters


def capture_station(browser, url: str, username: str, password: str, out: Path, send_step: bool) -> list[Path]:
    """The station page at every viewport; with ``send_step`` the page first sends a station
    step (:data:`STATION_TARGETS_MM`) and shows its result."""
    written = []
    for k, viewport in enumerate(VIEWPORTS):
        size = f"{viewport['width']}x{viewport['height']}"
        context = browser.new_context(viewport=viewport)
        page = context.new_page()
        page.goto(f"{url}/")
        log_in(context, page, url, username, password)
        page.goto(f"{url}/#/{STATION_PAGE}")
        page.wait_for_selector(".station-page[data-loaded]", timeout=READY_TIMEOUT_MS)
        if send_step:
            for box, (dof, mm) in STATION_TARGETS_MM[k].items():
                page.get_by_test_id(f"station-step-{box}-{dof}").fill(str(mm))
            page.click(".station-step-send")
            page.locator("dialog.confirm .confirm-ok").click()
            ended = page.locator('[data-testid="station-step-verdict"], [data-testid="station-step-refused"]')
            ended.wait_for(timeout=STATION_STEP_TIMEOUT_MS)
            if ended.get_attribute("data-testid") == "station-step-refused":
                raise SystemExit(f"the station step was refused: {ended.text_content()}")
        time.sleep(DEFAULT_SETTLE_S)
        page.evaluate("window.scrollTo(0, 0)")     # the sending scrolled: the sticky header would sit mid-page
        written.append(out / f"{STATION_PAGE}-{size}.png")
        page.screenshot(path=written[-1], full_page=True)
        context.close()
    return written


def station_shots(browser, out: Path) -> list[Path]:
    """A station of two boxes of its own, both at high pressure, holding control as the admin: its page."""
    with station_served() as station:
        username, password = CREDENTIALS["admin"]
        with station.client("admin") as admin:
            claim = admin.post("/api/control/claim", params={"force": "true", "reason": "screenshots"})
            assert claim.status_code == 200, claim.text
            pressure_high(admin)
        return capture_station(browser, station.url, username, password, out, send_step=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="a running server (default: start one with --clock virtual)")
    parser.add_argument("--username", default=CREDENTIALS["admin"][0])
    parser.add_argument("--password", default=CREDENTIALS["admin"][1])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    parser.add_argument("--pages", nargs="+", choices=(*PAGES, STATION_PAGE), default=(*PAGES, STATION_PAGE),
                        help="the pages to capture (default: all)")
    args = parser.parse_args(argv)
    pages = tuple(name for name in PAGES if name in args.pages)
    if not CHROMIUM.exists():
        raise SystemExit(f"{CHROMIUM} is missing (apt install chromium fonts-liberation)")
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    server, tmp = None, None
    try:
        if args.url is None and pages:
            tmp = Path(tempfile.mkdtemp(prefix="lbcb-screenshots-"))
            server = Server(data_dir=tmp / "data")
            server.start()
            server.create_users()
            record_demo_run(server)
            record_demo_hybrid_run(server)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                written = []
                if pages:
                    url = args.url.rstrip("/") if args.url else server.url
                    cycling = None if server is None else (lambda: start_cycling(server))
                    written += capture(browser, url, args.username, args.password, args.out, cycling, pages)
                if STATION_PAGE in args.pages and args.url:
                    written += capture_station(browser, args.url.rstrip("/"), args.username, args.password, args.out,
                                               send_step=False)
                elif STATION_PAGE in args.pages:
                    written += station_shots(browser, args.out)
                for path in written:
                    print(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)
            finally:
                browser.close()
    finally:
        if server is not None:
            server.stop()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
