"""Files the backend writes, written atomically: a reader or a crash sees the old
content or the new, never a half-written file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def write_atomic(path: Path, content: str | bytes, mode: int = 0o600) -> None:
    """Replace ``path`` with ``content``: temporary file, fsync, rename, fsync of the folder.

    Parameters
    ----------
    path : Path
        The file to write; its folder must exist.
    content : str or bytes
        Text is written as UTF-8.
    mode : int
        Permission bits of the new file (owner read/write by default).
    """
    path = Path(path)
    data = content.encode("utf-8") if isinstance(content, str) else content
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(temporary, mode)
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)          # the rename itself survives a power cut
    finally:
        os.close(folder)
