"""HTTP hardening as one ASGI middleware: a same-origin check on state-changing
requests and security headers on every response.

Origin check (cross-site request forgery). A browser sends ``Origin`` with a
POST, PUT, PATCH or DELETE, and ``Sec-Fetch-Site`` with every request.
SameSite cookies do not separate two ports of one host (they are the same
*site*), so a page served on another port could otherwise use the operator's
cookie. A state-changing request is refused with 403 when

- ``Origin`` is present and is neither the server's own origin (the scheme and
  the ``Host`` the request was sent to) nor in ``settings.allowed_origins``, or
- ``Origin`` is absent and ``Sec-Fetch-Site`` says the request came from
  another origin (``cross-site`` or ``same-site``).

Requests with neither header (curl, scripts with a Bearer token) pass.

Headers on every HTTP response: ``X-Content-Type-Options: nosniff``,
``X-Frame-Options: DENY`` and ``Content-Security-Policy: frame-ancestors 'none'``
(no framing, so no click-jacking of the e-stop), ``Referrer-Policy: no-referrer``;
``Cache-Control: no-store`` on ``/api/auth/`` responses (tokens, who is logged in);
over HTTPS (TLS in the server, or ``X-Forwarded-Proto: https`` from a trusted
proxy) ``Strict-Transport-Security``, so a browser that has seen the site once
never tries it in clear text again. Paths are taken below ``root_path`` (the
sub-path a reverse proxy serves the app under).
"""

from __future__ import annotations

import json
from collections.abc import Iterable

STATE_CHANGING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"content-security-policy", b"frame-ancestors 'none'"),
    (b"referrer-policy", b"no-referrer"),
)
NO_STORE_PREFIX = "/api/auth/"
HSTS = (b"strict-transport-security", b"max-age=31536000")
_FOREIGN_FETCH_SITES = frozenset({"cross-site", "same-site"})


def _header(scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


def cross_origin_refusal(scope, allowed_origins: Iterable[str]) -> str | None:
    """Why a request must be refused as cross-origin, or None when it may proceed.

    Parameters
    ----------
    scope : dict
        The ASGI HTTP scope.
    allowed_origins : iterable of str
        Origins trusted besides the server's own, e.g. ``"http://lab-pc:3000"``.
    """
    if scope.get("method") not in STATE_CHANGING_METHODS:
        return None
    origin = _header(scope, b"origin")
    if origin is not None:
        own = f"{scope.get('scheme', 'http')}://{_header(scope, b'host')}"
        if origin == own or origin in set(allowed_origins):
            return None
        return f"origin {origin[:200]!r} is not allowed to change anything here"
    fetch_site = _header(scope, b"sec-fetch-site")
    if fetch_site in _FOREIGN_FETCH_SITES:
        return f"a {fetch_site} request may not change anything here"
    return None


class HttpSecurityMiddleware:
    """The origin check and the security headers (see the module docstring).

    Parameters
    ----------
    app : ASGI application
    allowed_origins : iterable of str
        ``settings.allowed_origins``.
    """

    def __init__(self, app, allowed_origins: Iterable[str] = ()):
        self.app = app
        self.allowed_origins = tuple(allowed_origins)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = list(SECURITY_HEADERS)
        path = scope.get("path", "").removeprefix(scope.get("root_path", ""))
        if path.startswith(NO_STORE_PREFIX):
            extra.append((b"cache-control", b"no-store"))
        if scope.get("scheme") == "https":
            extra.append(HSTS)

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                present = {key.lower() for key, _ in message.get("headers", ())}
                headers = list(message.get("headers", ()))
                headers += [(key, value) for key, value in extra if key not in present]
                message = {**message, "headers": headers}
            await send(message)

        refusal = cross_origin_refusal(scope, self.allowed_origins)
        if refusal is not None:
            body = json.dumps({"detail": refusal}).encode()
            await send_with_headers({"type": "http.response.start", "status": 403,
                                     "headers": [(b"content-type", b"application/json"),
                                                 (b"content-length", str(len(body)).encode())]})
            await send_with_headers({"type": "http.response.body", "body": body})
            return
        await self.app(scope, receive, send_with_headers)
