"""The 3D view in Chromium: viser's client through ``/viser/`` with a session, refused without one.

Chromium's software WebGL is slow on a small machine: the waits for the canvas
are long, and nothing here times the rendering.
"""

from __future__ import annotations

import pytest
import viser

SCENE_TIMEOUT_MS = 90_000
PROTOCOL = f"viser-v{viser.__version__}"


@pytest.mark.browser
def test_the_3d_view_loads_through_viser_with_a_session(page_as, server):
    page = page_as("viewer", "#/view3d")
    assert page.locator("#view3d-frame").get_attribute("src") == "/viser/"
    frame = page.frame_locator("#view3d-frame")
    frame.locator("canvas").first.wait_for(state="attached", timeout=SCENE_TIMEOUT_MS)
    # viser's panel is built from messages that came over the proxied websocket
    frame.get_by_text("Colour by").first.wait_for(timeout=SCENE_TIMEOUT_MS)
    # leaving the page removes the frame (and with it viser's WebGL and its socket)
    page.goto(f"{server.url}/#/monitor")
    page.locator("#page-monitor").wait_for(state="attached")
    assert page.locator("#view3d-frame").count() == 0


@pytest.mark.browser
def test_the_3d_view_is_refused_without_a_session(browser, server):
    context = browser.new_context()
    try:
        assert context.request.get(f"{server.url}/viser/").status == 401
        page = context.new_page()
        page.goto(f"{server.url}/viser/")
        assert page.locator("canvas").count() == 0
        # the websocket is refused before it opens, even with viser's subprotocol and our own origin
        outcome = page.evaluate("""(protocol) => new Promise((resolve) => {
            const socket = new WebSocket(location.origin.replace(/^http/, "ws") + "/viser", protocol);
            socket.onopen = () => resolve("open");
            socket.onclose = (event) => resolve(`closed ${event.code}`);
        })""", PROTOCOL)
        assert outcome.startswith("closed"), outcome
    finally:
        context.close()
