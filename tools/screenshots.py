"""Screenshots of every dashboard page at 1280×800 and 820×1180 (tablet).

Writes ``docs/screenshots/<page>-1280x800.png`` and ``<page>-820x1180.png`` for
login, monitor, control, hybrid, settings, archive, view3d, invitations and users (full-page captures at that
viewport width, so anything cut off or overlapping below the fold shows too).

Without ``--url`` it starts its own ``lbcb-om serve --clock virtual`` (as the browser
tests do: temporary data folder, a user per role), brings the box to high pressure and
records a short run of steps and a short hybrid run, so the monitor, archive and hybrid
pages show data. With ``--url`` it
logs in to that server as ``--username``/``--password`` and only looks.

    .venv/bin/python tools/screenshots.py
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

VIEWPORTS = ({"width": 1280, "height": 800}, {"width": 820, "height": 1180})
PAGES = ("monitor", "control", "hybrid", "settings", "archive", "view3d", "invitations", "users")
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


def capture(browser, url: str, username: str, password: str, out: Path, before_monitor=None) -> list[Path]:
    """Every page at every viewport (``before_monitor()`` called before each monitor
    capture, if given); the files written."""
    written = []
    for viewport in VIEWPORTS:
        size = f"{viewport['width']}x{viewport['height']}"
        context = browser.new_context(viewport=viewport)
        page = context.new_page()
        page.goto(f"{url}/")
        page.wait_for_selector("#login:not([hidden]) input", timeout=READY_TIMEOUT_MS)
        written.append(out / f"login-{size}.png")
        page.screenshot(path=written[-1], full_page=True)
        response = context.request.post(f"{url}/api/auth/login", data={"username": username, "password": password})
        if not response.ok:
            raise SystemExit(f"login as {username} failed: {response.status} {response.text()}")
        page.reload()                   # the session cookie is set: the shell enters
        for name in PAGES:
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="a running server (default: start one with --clock virtual)")
    parser.add_argument("--username", default=CREDENTIALS["admin"][0])
    parser.add_argument("--password", default=CREDENTIALS["admin"][1])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    args = parser.parse_args(argv)
    if not CHROMIUM.exists():
        raise SystemExit(f"{CHROMIUM} is missing (apt install chromium fonts-liberation)")
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    server, tmp = None, None
    try:
        if args.url is None:
            tmp = Path(tempfile.mkdtemp(prefix="lbcb-screenshots-"))
            server = Server(data_dir=tmp / "data")
            server.start()
            server.create_users()
            record_demo_run(server)
            record_demo_hybrid_run(server)
        url = args.url.rstrip("/") if args.url else server.url
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                cycling = None if server is None else (lambda: start_cycling(server))
                for path in capture(browser, url, args.username, args.password, args.out, cycling):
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
