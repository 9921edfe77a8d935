"""Session tokens kept out of the server's logs.

Websocket clients may pass their session as ``?token=…`` (a browser cannot set
headers on a websocket). uvicorn logs every request line and websocket
handshake with its query string (``uvicorn.access``, ``uvicorn.error``), so
:func:`install` puts a filter on those loggers that replaces the value of any
``token`` query parameter with ``[redacted]`` before a record is formatted.
"""

from __future__ import annotations

import logging
import re

LOGGERS = ("uvicorn.access", "uvicorn.error")
_QUERY_TOKEN = re.compile(r"([?&;](?:token|access_token)=)[^&;\s\"']*", re.IGNORECASE)
REDACTED = "[redacted]"


def redact(text: str) -> str:
    """``text`` with every ``token=`` query value replaced."""
    return _QUERY_TOKEN.sub(lambda m: m.group(1) + REDACTED, text)


class RedactQueryTokens(logging.Filter):
    """Rewrites a record's message and string arguments; never drops a record."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: redact(v) if isinstance(v, str) else v for k, v in record.args.items()}
        return True


def install(logger_names=LOGGERS) -> None:
    """Add the filter to each named logger, once (idempotent)."""
    for name in logger_names:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactQueryTokens) for f in logger.filters):
            logger.addFilter(RedactQueryTokens())
