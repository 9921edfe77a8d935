"""The dashboard in headless Chromium over HTTPS: TLS in the server, and nginx under /lbcb.

The contexts ignore certificate errors (the test CA is not in Chromium's store);
that is the context's setting only. Chromium's software WebGL is slow on a
small machine: the waits for the 3D view are long and nothing here is timed.
"""

from __future__ import annotations

import pytest
from servers import ADMIN_PASSWORD

READY_TIMEOUT_MS = 30_000
SCENE_TIMEOUT_MS = 90_000
VIEWPORT = {"width": 1280, "height": 800}


def _logged_in_page(browser, base: str, route: str):
    context = browser.new_context(ignore_https_errors=True, viewport=VIEWPORT)
    response = context.request.post(f"{base}/api/auth/login", data={"username": "admin", "password": ADMIN_PASSWORD})
    assert response.ok, response.text()
    page = context.new_page()
    page.goto(f"{base}/{route}")
    page.wait_for_selector('body[data-user="admin"]', state="attached", timeout=READY_TIMEOUT_MS)
    return context, page


@pytest.mark.browser
def test_the_page_and_the_3d_view_load_over_https(browser, tls_server):
    context, page = _logged_in_page(browser, tls_server.base, "#/view3d")
    try:
        page.locator("#sb-connection", has_text="live").wait_for(timeout=READY_TIMEOUT_MS)   # WSS telemetry
        frame = page.frame_locator("#view3d-frame")
        frame.locator("canvas").first.wait_for(state="attached", timeout=SCENE_TIMEOUT_MS)
        frame.get_by_text("Colour by").first.wait_for(timeout=SCENE_TIMEOUT_MS)   # over the proxied WSS
    finally:
        context.close()


@pytest.mark.browser
def test_a_guest_watches_through_an_invitation_under_the_sub_path(browser, proxied):
    admin_context, admin = _logged_in_page(browser, proxied.base, "#/invitations")
    guest_context = browser.new_context(ignore_https_errors=True, viewport=VIEWPORT)
    try:
        admin.fill("#invite-label", "Sponsor in the browser")
        admin.click("#invite-create")
        link = admin.locator("#invite-link").input_value(timeout=READY_TIMEOUT_MS)
        assert link.startswith(f"{proxied.base}/invite/")

        guest = guest_context.new_page()
        guest.goto(link)
        guest.get_by_role("button", name="Watch").click()
        guest.wait_for_selector('body[data-user="guest: Sponsor in the browser"]', state="attached",
                                timeout=READY_TIMEOUT_MS)
        guest.locator("#sb-connection", has_text="live").wait_for(timeout=READY_TIMEOUT_MS)
        assert guest.locator("#estop").is_disabled()                  # a viewer: nothing to command
        assert guest.locator('nav a[data-route="invitations"]').count() == 0

        admin.locator("#sb-watchers-who > summary").click()
        admin.locator("#sb-watcher-list li[data-kind='invitation']",
                      has_text="guest: Sponsor in the browser").wait_for(timeout=READY_TIMEOUT_MS)

        admin.reload()
        admin.locator("button.invite-revoke").first.click()
        admin.locator("#invite-table tr[data-state='revoked']").first.wait_for(timeout=READY_TIMEOUT_MS)
        guest.goto(link)
        assert "withdrawn" in guest.content()
    finally:
        guest_context.close()
        admin_context.close()
