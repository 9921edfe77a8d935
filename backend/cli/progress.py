"""A progress bar for the long commands (``calibrate``, ``bench``, ``hybrid run``, ``export``).

On a terminal it draws, on stderr, what is done, the bar, the elapsed time and
the time remaining (rich); with ``--json``, or when stderr is not a terminal
(a pipe, a log file, CI), it prints nothing, so that what a script reads is
the command's own output only.

    with progress_bar("hybrid run", total=steps, quiet=args.json) as bar:
        for ...:
            bar.advance()

``total=None`` draws a spinner and a count until :meth:`ProgressBar.update`
gives the total. The bar is closed (and the line it used left clean) on any
exit, Ctrl-C included: a command stops its own work in its ``except
KeyboardInterrupt`` and says so.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import IO, Iterator

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TaskID, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)


class ProgressBar:
    """One task's bar; every method does nothing when the bar is not drawn."""

    def __init__(self, progress: Progress | None, task: TaskID | None):
        self._progress, self._task = progress, task

    @property
    def shown(self) -> bool:
        """Whether a bar is drawn (a terminal, and not quiet)."""
        return self._progress is not None

    def advance(self, amount: float = 1.0) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, amount)

    def update(self, completed: float | None = None, *, total: float | None = None,
               description: str | None = None) -> None:
        """Set what is done, the total (once known) or the description."""
        if self._progress is None:
            return
        fields = {key: value for key, value in (("completed", completed), ("total", total),
                                                ("description", description)) if value is not None}
        self._progress.update(self._task, **fields)


def shows_progress(quiet: bool = False, stream: IO | None = None) -> bool:
    """Whether a bar would be drawn: ``stream`` (stderr) is a terminal and not ``quiet``."""
    stream = sys.stderr if stream is None else stream
    return not quiet and hasattr(stream, "isatty") and stream.isatty()


@contextmanager
def progress_bar(description: str, total: float | None = None, *, quiet: bool = False,
                 stream: IO | None = None) -> Iterator[ProgressBar]:
    """A bar for ``description`` out of ``total`` units, drawn on ``stream`` (stderr) when
    :func:`shows_progress`; the bar is removed when the block ends."""
    stream = sys.stderr if stream is None else stream
    if not shows_progress(quiet, stream):
        yield ProgressBar(None, None)
        return
    progress = Progress(SpinnerColumn(), TextColumn("[progress.description]{task.description}"), BarColumn(),
                        MofNCompleteColumn(), TextColumn("elapsed"), TimeElapsedColumn(), TextColumn("left"),
                        TimeRemainingColumn(), console=Console(file=stream), transient=True)
    with progress:
        yield ProgressBar(progress, progress.add_task(description, total=total))
