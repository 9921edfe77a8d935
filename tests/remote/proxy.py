"""nginx started on loopback in front of a backend, with the documented configuration.

:func:`start_nginx` fills ``docs/deployment/nginx-lbcb.conf`` (listen address,
certificate, key, backend) into a minimal ``nginx.conf`` whose every path is in
a temporary folder, and runs ``nginx`` in the foreground as a child process.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

ROOT = "/lbcb"                      # the sub-path the documented configuration serves the app under
SITE_CONFIG = Path(__file__).resolve().parents[2] / "docs" / "deployment" / "nginx-lbcb.conf"
NGINX = shutil.which("nginx") or "/usr/sbin/nginx"
START_TIMEOUT_S = 15.0

MAIN_CONFIG = """daemon off;
worker_processes 1;
pid {folder}/nginx.pid;
error_log {folder}/error.log warn;
events {{ worker_connections 256; }}
http {{
    access_log {folder}/access.log;
    client_body_temp_path {folder}/body;
    proxy_temp_path {folder}/proxy;
    fastcgi_temp_path {folder}/fastcgi;
    uwsgi_temp_path {folder}/uwsgi;
    scgi_temp_path {folder}/scgi;
    include {folder}/site.conf;
}}
"""


def nginx_available() -> bool:
    return Path(NGINX).exists()


def start_nginx(folder: Path, port: int, cert: Path, key: Path, backend_port: int) -> subprocess.Popen:
    """nginx on ``127.0.0.1:port`` (TLS with ``cert``/``key``) proxying ``/lbcb/`` to the backend."""
    folder.mkdir(parents=True, exist_ok=True)
    site = (SITE_CONFIG.read_text().replace("@LISTEN@", f"127.0.0.1:{port}").replace("@CERT@", str(cert))
            .replace("@KEY@", str(key)).replace("@BACKEND@", f"127.0.0.1:{backend_port}"))
    (folder / "site.conf").write_text(site)
    (folder / "nginx.conf").write_text(MAIN_CONFIG.format(folder=folder))
    process = subprocess.Popen([NGINX, "-p", str(folder), "-c", str(folder / "nginx.conf"),
                                "-e", str(folder / "error.log")],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"nginx exited with {process.returncode}: {process.stderr.read().decode()}"
                               f"{(folder / 'error.log').read_text() if (folder / 'error.log').exists() else ''}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return process
        except OSError:
            time.sleep(0.1)
    process.kill()
    raise RuntimeError("nginx did not listen within 15 s")


def stop_nginx(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
