"""TLS in the server: ``lbcb-om serve --tls-cert --tls-key``.

A throwaway CA and server certificate are made in the test; the clients verify
against that CA. HTTPS and WSS share the one port; plain HTTP to it gets no
page; the session cookie is ``Secure``; responses carry HSTS; the 3D view's
websocket works through the proxy under TLS; a non-loopback ``--host`` without
TLS refuses to start and says why.
"""

from __future__ import annotations

import asyncio
import json
import socket
import ssl
import subprocess
import sys
import time

import httpx
import pytest
from servers import ADMIN_PASSWORD
from tls_material import make_tls_files
from websockets.asyncio.client import connect


def _ssl_context(ca) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=str(ca))


def test_https_verifies_against_the_test_ca_and_sends_hsts(tls_server):
    response = httpx.get(f"{tls_server.base}/", verify=tls_server.verify, timeout=10)
    assert response.status_code == 200 and "<html" in response.text.lower()
    assert response.headers["strict-transport-security"].startswith("max-age=")
    with pytest.raises(httpx.ConnectError):               # an unknown CA is not trusted
        httpx.get(f"{tls_server.base}/api/health", timeout=10)


def test_the_session_cookie_is_secure_under_tls(tls_server):
    cookie = tls_server.login().headers["set-cookie"]
    assert "lbcb_session=" in cookie
    attributes = {part.strip().split("=")[0].lower() for part in cookie.split(";")}
    assert {"secure", "httponly"} <= attributes


def test_plain_http_to_the_tls_port_gets_no_page(tls_server):
    with socket.create_connection(("127.0.0.1", tls_server.port), timeout=10) as plain:
        plain.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        received = b""
        try:
            while chunk := plain.recv(65536):
                received += chunk
        except (ConnectionResetError, TimeoutError):
            pass
    assert b"<html" not in received.lower() and b"LBCB" not in received


def test_wss_telemetry_and_commands_with_the_test_ca(tls_server):
    token = tls_server.login().json()["token"]
    url = tls_server.base.replace("https://", "wss://")
    context = _ssl_context(tls_server.files.ca)

    async def exchange():
        async with connect(f"{url}/ws/telemetry?token={token}", ssl=context) as telemetry:
            await telemetry.send(json.dumps({"signals": ["stroke"], "rate_hz": 20, "history_s": 0}))
            kinds = {json.loads(await telemetry.recv())["type"] for _ in range(3)}
        async with connect(f"{url}/ws/commands?token={token}", ssl=context) as commands:
            await commands.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "status"}))
            reply = json.loads(await commands.recv())
        return kinds, reply

    kinds, reply = asyncio.run(exchange())
    assert "sample" in kinds
    assert reply["id"] == 1 and "result" in reply


def test_the_3d_view_and_its_websocket_work_under_tls(tls_server):
    with tls_server.client() as admin:
        page = admin.get("/viser/")
    assert page.status_code == 200 and "<html" in page.text.lower()
    token = tls_server.login().json()["token"]
    url = tls_server.base.replace("https://", "wss://")

    async def first_message():
        async with connect(f"{url}/viser?token={token}", ssl=_ssl_context(tls_server.files.ca)) as scene:
            return await asyncio.wait_for(scene.recv(), 20)

    assert len(asyncio.run(first_message())) > 0


def test_the_gateway_reaches_a_tls_backend(tls_server):
    """A backend serving TLS starts its gateway, which reaches it by its link (a Unix-domain
    socket, no TLS needed): a remote session opens and reads the control point (both
    answered by the backend)."""
    deadline = time.monotonic() + 60
    while True:
        try:
            sock = socket.create_connection(("127.0.0.1", tls_server.text_port), timeout=30)
            break
        except OSError:
            assert time.monotonic() < deadline, "the gateway's text port never opened"
            time.sleep(0.2)
    with sock:
        replies = sock.makefile("r", encoding="ascii", newline="\n")
        sock.sendall(b"open-session\ttls\r\n")
        assert replies.readline().split("\t")[0] == "OK"
        sock.sendall(b"get-control-point\tcp\tMDL-00-01\r\n")
        point = replies.readline().rstrip("\r\n").split("\t")
        assert point[:2] == ["OK", "0"] and "MDL-00-01" in point
        sock.sendall(b"close-session\tbye\r\n")
        assert replies.readline().startswith("OK")


def _serve(*options, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(tmp_path / "data"),
                           "--no-gateway", *options], capture_output=True, text=True, timeout=60,
                          env={"LBCB_OM_ADMIN_PASSWORD": ADMIN_PASSWORD, "PATH": "/usr/bin:/bin"})


def test_a_network_host_without_tls_refuses_to_start_and_says_why(tmp_path):
    refused = _serve("--host", "0.0.0.0", tmp_path=tmp_path)
    assert refused.returncode == 2
    assert "clear text" in refused.stderr and "--tls-cert" in refused.stderr and "--insecure-http" in refused.stderr
    assert not (tmp_path / "data").exists()             # refused before anything was made


def test_a_certificate_without_its_key_is_refused(tmp_path):
    files = make_tls_files(tmp_path)
    refused = _serve("--tls-cert", str(files.cert), tmp_path=tmp_path)
    assert refused.returncode == 2 and "--tls-key" in refused.stderr


def test_forwarded_headers_from_an_untrusted_address_are_ignored(tls_server):
    """No --trusted-proxy: a client claiming another address is recorded as what it is."""
    with tls_server.client() as admin:
        created = admin.post("/api/invitations", json={"label": "forger", "hours": 1}).json()
        with httpx.Client(verify=tls_server.verify, timeout=10) as guest:
            used = guest.post(created["link"], headers={"X-Forwarded-For": "203.0.113.7"}, follow_redirects=False)
        assert used.status_code == 303
        use = admin.get("/api/events", params={"kind": "invitation-use", "limit": 1}).json()[0]
    assert use["data"]["address"] == "127.0.0.1"


def _options(**given):
    from argparse import Namespace

    return Namespace(**{"host": "127.0.0.1", "tls_cert": None, "tls_key": None, "insecure_http": False,
                        "no_gateway": True, **given})


def test_which_transports_may_start(tmp_path):
    from backend.cli.serve_cmd import transport_refusal

    files = make_tls_files(tmp_path)
    assert transport_refusal(_options()) is None
    assert transport_refusal(_options(host="::1")) is None
    assert transport_refusal(_options(host="localhost")) is None
    assert "clear text" in transport_refusal(_options(host="192.0.2.10"))
    assert transport_refusal(_options(host="192.0.2.10", insecure_http=True)) is None
    assert transport_refusal(_options(host="0.0.0.0", tls_cert=files.cert, tls_key=files.key)) is None
    assert transport_refusal(_options(tls_cert=files.cert, tls_key=files.key, no_gateway=False)) is None
    assert "no such file" in transport_refusal(_options(tls_cert=tmp_path / "missing.pem", tls_key=files.key))


def test_a_root_path_is_a_clean_sub_path():
    from argparse import ArgumentTypeError

    from backend.cli.serve_cmd import _root_path

    assert _root_path("/lbcb/") == "/lbcb" and _root_path("/labs/lbcb") == "/labs/lbcb" and _root_path("") == ""
    for bad in ("lbcb", "/lb cb", "/a/../b", "/.", "/x?y", "//x"):
        with pytest.raises(ArgumentTypeError):
            _root_path(bad)
