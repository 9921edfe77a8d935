"""Remote-access fixtures: servers with TLS or behind nginx, and Chromium.

- ``tls_server`` (session): ``lbcb-om serve --tls-cert --tls-key --remote-control`` with a
  certificate from a throwaway CA made here and its gateway; ``.files`` the PEM files,
  ``.verify`` an SSL context trusting that CA, ``.text_port`` the gateway's text protocol.
- ``proxied`` (session): ``serve --root-path /lbcb --trusted-proxy 127.0.0.1``
  behind nginx (``docs/deployment/nginx-lbcb.conf``) ending TLS on another
  loopback port; ``.base`` is ``https://127.0.0.1:<port>/lbcb``, ``.origin`` the
  proxy's origin, ``.context`` trusts the test CA. Skips without nginx.
- ``browser`` (module): headless Chromium from ``/usr/bin/chromium`` (as in
  ``tests/browser/conftest.py``).
"""

from __future__ import annotations

import ssl
from pathlib import Path

import pytest
from proxy import ROOT, nginx_available, start_nginx, stop_nginx
from servers import RemoteServer, free_port
from tls_material import make_tls_files

REMOTE_DIR = Path(__file__).resolve().parent
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]


def pytest_configure(config):
    config.addinivalue_line("markers", "browser: drives the dashboard in headless Chromium")


# The session's servers stop after the last test of this directory, not at the session's
# end: idle, each still takes a tenth of a core. tests/conftest.py runs this directory's
# tests one after another (and on one xdist worker), so none comes after that.
_STOPPERS: list = []
_STOPPED: list[str] = []


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item, nextitem):
    if _STOPPERS and (nextitem is None or REMOTE_DIR not in nextitem.path.parents):
        while _STOPPERS:
            name, stop = _STOPPERS.pop()
            stop()
            _STOPPED.append(name)


@pytest.fixture(autouse=True)
def _servers_still_running(request):
    """A remote test after the directory's servers were stopped would fail obscurely: say why."""
    stopped = [name for name in _STOPPED if name in request.fixturenames]
    if stopped:
        pytest.fail(f"{', '.join(stopped)} stopped after the last tests/remote test, and this one came "
                    "later: tests/conftest.py should have kept the directory's tests together")


@pytest.fixture(scope="session")
def tls_server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tls")
    files = make_tls_files(folder)
    text_port = free_port()
    server = RemoteServer(data_dir=folder / "data", verify=ssl.create_default_context(cafile=str(files.ca)),
                          options=["--tls-cert", str(files.cert), "--tls-key", str(files.key), "--remote-control",
                                   "--gateway-port", str(text_port), "--openfresco-port", str(free_port())])
    server.files = files
    server.text_port = text_port
    try:
        server.start()
        _STOPPERS.append(("tls_server", server.stop))
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def proxied(tmp_path_factory):
    if not nginx_available():
        pytest.skip("nginx is missing (apt install nginx-light)")
    folder = tmp_path_factory.mktemp("proxy")
    files = make_tls_files(folder)
    context = ssl.create_default_context(cafile=str(files.ca))
    proxy_port = free_port()
    backend = RemoteServer(data_dir=folder / "data", options=["--root-path", ROOT, "--trusted-proxy", "127.0.0.1"],
                           verify=context, url=f"https://127.0.0.1:{proxy_port}{ROOT}")
    backend.context = context
    backend.origin = f"https://127.0.0.1:{proxy_port}"
    nginx = None
    try:
        backend.start()
        nginx = start_nginx(folder / "nginx", proxy_port, files.cert, files.key, backend.port)
        _STOPPERS.append(("proxied", lambda: (stop_nginx(nginx), backend.stop())))
        yield backend
    finally:
        if nginx is not None:
            stop_nginx(nginx)
        backend.stop()


@pytest.fixture(scope="module")
def browser():
    """Debian's Chromium, one Playwright per module (see tests/browser/conftest.py for why)."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt install chromium fonts-liberation)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield instance
        instance.close()
