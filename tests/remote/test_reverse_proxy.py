"""Behind a reverse proxy under a sub-path: nginx with ``docs/deployment/nginx-lbcb.conf``.

nginx (Debian's ``nginx-light``) ends TLS on a loopback port with the test's
certificate and forwards ``/lbcb/`` to ``lbcb-om serve --root-path /lbcb
--trusted-proxy 127.0.0.1`` on another. Through it: the page and its scripts,
login (a ``Secure`` cookie scoped to ``/lbcb``, HSTS: the proxy's
``X-Forwarded-Proto`` is believed), live telemetry and commands over WSS, the
3D view at ``/lbcb/viser/`` and its websocket, an invitation link under the
sub-path.
"""

from __future__ import annotations

import asyncio
import json

import httpx
from proxy import ROOT
from servers import ADMIN_PASSWORD
from websockets.asyncio.client import connect


def test_the_page_and_its_scripts_load_under_the_sub_path(proxied):
    with httpx.Client(verify=proxied.context, timeout=10) as http:
        bare = http.get(f"{proxied.origin}{ROOT}")
        assert bare.status_code == 301 and bare.headers["location"].endswith(f"{ROOT}/")
        page = http.get(f"{proxied.base}/")
        assert page.status_code == 200 and 'src="js/app.js"' in page.text
        assert page.headers["strict-transport-security"].startswith("max-age=")
        assert http.get(f"{proxied.base}/js/core/base.js").status_code == 200


def test_login_through_the_proxy_gives_a_secure_cookie_for_the_sub_path(proxied):
    response = httpx.post(f"{proxied.base}/api/auth/login", verify=proxied.context, timeout=15,
                          json={"username": "admin", "password": ADMIN_PASSWORD},
                          headers={"Origin": proxied.origin})      # a browser's login: same origin
    assert response.status_code == 200, response.text
    attributes = [part.strip().lower() for part in response.headers["set-cookie"].split(";")]
    assert "secure" in attributes and f"path={ROOT}" in attributes


def test_live_telemetry_and_a_command_over_wss_through_the_proxy(proxied):
    with proxied.client() as admin:
        assert admin.post("/api/control/claim").status_code == 200
        token = admin.headers["authorization"].removeprefix("Bearer ")
    url = proxied.base.replace("https://", "wss://")

    async def estop_and_watch() -> list[int]:
        phases = []
        async with connect(f"{url}/ws/telemetry?token={token}", ssl=proxied.context) as telemetry, \
                connect(f"{url}/ws/commands?token={token}", ssl=proxied.context) as commands:
            await telemetry.send(json.dumps({"signals": ["phase"], "rate_hz": 50, "history_s": 0}))
            await commands.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "estop"}))
            assert json.loads(await commands.recv())["result"] == {"estop": True}
            async with asyncio.timeout(20):
                while 8 not in phases:                   # PHASES[8] == "e-stop"
                    message = json.loads(await telemetry.recv())
                    if message["type"] == "sample":
                        phases.append(message["values"]["phase"])
            await commands.send(json.dumps({"jsonrpc": "2.0", "id": 2, "method": "fault_reset"}))
            assert "result" in json.loads(await commands.recv())
        return phases

    assert 8 in asyncio.run(estop_and_watch())


def test_the_3d_view_through_the_proxy(proxied):
    with proxied.client() as admin:
        page = admin.get("/viser/")
        token = admin.headers["authorization"].removeprefix("Bearer ")
    assert page.status_code == 200 and "<html" in page.text.lower()
    url = proxied.base.replace("https://", "wss://")

    async def first_message():
        async with connect(f"{url}/viser?token={token}", ssl=proxied.context) as scene:
            return await asyncio.wait_for(scene.recv(), 20)

    assert len(asyncio.run(first_message())) > 0


def test_an_invitation_link_points_at_the_proxy_and_its_sub_path(proxied):
    with proxied.client() as admin:
        created = admin.post("/api/invitations", json={"label": "remote sponsor", "hours": 1}).json()
    assert created["link"] == f"{proxied.base}/invite/{created['token']}"
    with httpx.Client(verify=proxied.context, timeout=10) as guest:
        used = guest.post(created["link"], headers={"Origin": proxied.origin}, follow_redirects=False)
        assert used.status_code == 303 and used.headers["location"] == f"{ROOT}/"
        me = guest.get(f"{proxied.base}/api/auth/me")
    assert me.status_code == 200 and me.json()["guest"] is True
