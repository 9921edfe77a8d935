"""Offset/limit paging shared by the list functions."""

from __future__ import annotations

MAX_PAGE = 1000


def check_page(offset: int, limit: int) -> None:
    """Refuse a negative offset or a limit outside 1-:data:`MAX_PAGE`.

    Raises
    ------
    ValueError
    """
    if offset < 0:
        raise ValueError(f"offset must be >= 0, got {offset}")
    if not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"limit must be within 1-{MAX_PAGE}, got {limit}")
