"""Secrets kept out of the server's logs.

uvicorn logs every request line and websocket handshake with its path and
query string (``uvicorn.access``, ``uvicorn.error``), and at ``--log-level
trace`` every ASGI scope and message (``uvicorn.asgi``). What may carry a
secret there:

- a ``token`` (or ``access_token``) query parameter: websocket clients may pass
  their session as ``?token=…`` (a browser cannot set headers on a websocket);
- an invitation link's path, ``/invite/<token>`` (:mod:`backend.api.routes.invitation_links`),
  also found in a ``Referer``;
- an ``Authorization`` header's credentials and the session cookie's value,
  should a header ever be logged.

:func:`install` puts a filter on those loggers that replaces each secret with
``[redacted]`` before a record is formatted. No other route carries a secret
in its path or query.
"""

from __future__ import annotations

import logging
import re

from backend.api.deps import SESSION_COOKIE

LOGGERS = ("uvicorn.access", "uvicorn.error", "uvicorn.asgi")
REDACTED = "[redacted]"
_SECRETS = (
    # a query parameter, also as the start of a logged query string (b'token=…')
    re.compile(r"((?:^|[?&;'\"\s])(?:token|access_token)=)[^&;\s\"']*", re.IGNORECASE),
    re.compile(r"(/invite/)[^/?#&;\s\"']+", re.IGNORECASE),
    # "Authorization: Bearer …", (b'authorization', b'Bearer …'), 'authorization': '…'
    re.compile(r"(authorization['\"]?\s*[:=,]\s*b?['\"]?(?:[A-Za-z][\w.+-]*\s+)?)[^\s'\",;)]+", re.IGNORECASE),
    re.compile(rf"({SESSION_COOKIE}=)[^;\s\"',]+"),
)


def redact(text: str) -> str:
    """``text`` with every secret above replaced."""
    for secret in _SECRETS:
        text = secret.sub(lambda m: m.group(1) + REDACTED, text)
    return text


def _redacted(value):
    if isinstance(value, str):
        return redact(value)
    if isinstance(value, bytes | dict | list | tuple):     # an ASGI scope or message, a header list
        return redact(repr(value))
    return value


class RedactSecrets(logging.Filter):
    """Rewrites a record's message and arguments; never drops a record."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redacted(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redacted(v) for k, v in record.args.items()}
        return True


def install(logger_names=LOGGERS) -> None:
    """Add the filter to each named logger, once (idempotent)."""
    for name in logger_names:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactSecrets) for f in logger.filters):
            logger.addFilter(RedactSecrets())
