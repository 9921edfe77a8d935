"""Free space of the data folder, and a warning before it runs out.

The database, the step journal and the sample archive all live in the data
folder; when its disk fills, SQLite fails every commit ("database or disk is
full"). The space is *low* below ``settings.low_disk_free_bytes`` or below
``settings.low_disk_free_fraction`` of the disk, whichever comes first:
``/api/health`` is then "degraded" and :func:`watch` logs a warning.
"""

from __future__ import annotations

import asyncio
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

from backend.core.config import Settings

log = logging.getLogger(__name__)
CHECK_PERIOD_S = 30.0


@dataclass(frozen=True)
class DiskSpace:
    """The disk holding the data folder: sizes in bytes."""

    path: Path
    free_bytes: int
    total_bytes: int
    low: bool

    def report(self) -> dict:
        return {"path": str(self.path), "free_bytes": self.free_bytes, "total_bytes": self.total_bytes,
                "low": self.low}


def measure(settings: Settings) -> DiskSpace:
    """The free space of ``settings.data_dir`` and whether it is low."""
    usage = shutil.disk_usage(settings.data_dir)
    low = (usage.free < settings.low_disk_free_bytes
           or usage.free < settings.low_disk_free_fraction * usage.total)
    return DiskSpace(settings.data_dir, usage.free, usage.total, low)


async def watch(settings: Settings, period_s: float = CHECK_PERIOD_S) -> None:
    """Log a warning when the space becomes low (again every hour while it stays low), and when it recovers."""
    warned_checks = None
    repeat = max(1, round(3600.0 / period_s))
    while True:
        space = await asyncio.to_thread(measure, settings)
        if space.low:
            if warned_checks is None or warned_checks >= repeat:
                log.warning("low disk space in %s: %.2f GiB free of %.2f GiB; the database and the archive "
                            "stop when it is full", space.path, space.free_bytes / 2**30, space.total_bytes / 2**30)
                warned_checks = 0
            warned_checks += 1
        elif warned_checks is not None:
            log.info("disk space in %s is sufficient again (%.2f GiB free)", space.path, space.free_bytes / 2**30)
            warned_checks = None
        await asyncio.sleep(period_s)
