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
KeyboardInterrupt``, says so with :func:`say_interrupted` (the bar's count
says how far it got, drawn or not) and exits :data:`EXIT_INTERRUPTED`.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from contextlib import contextmanager
from typing import IO, Iterator

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TaskID, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)

#: Exit status of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_INTERRUPTED = 130


class ProgressBar:
    """One task's bar. What is done and the total are counted whether or not a bar is
    drawn (the message of an interrupted command says them); drawing happens only
    when :attr:`shown`."""

    def __init__(self, progress: Progress | None, task: TaskID | None, total: float | None = None):
        self._progress, self._task = progress, task
        self.completed: float = 0.0
        self.total: float | None = total

    @property
    def shown(self) -> bool:
        """Whether a bar is drawn (a terminal, and not quiet)."""
        return self._progress is not None

    def advance(self, amount: float = 1.0) -> None:
        self.completed += amount
        if self._progress is not None:
            self._progress.advance(self._task, amount)

    def print(self, text: str) -> None:
        """``text`` on stdout, the command's own output, as ``print`` would: when a bar is
        drawn it is taken off the terminal first and drawn again below the text, so the
        two never share a line (stdout keeps exactly what it has without a bar)."""
        if self._progress is None:
            print(text, flush=True)
            return
        self._progress.stop()                 # transient: the bar's line is cleared
        print(text, flush=True)
        self._progress.start()

    def update(self, completed: float | None = None, *, total: float | None = None,
               description: str | None = None) -> None:
        """Set what is done, the total (once known) or the description."""
        if completed is not None:
            self.completed = completed
        if total is not None:
            self.total = total
        if self._progress is None:
            return
        fields = {key: value for key, value in (("completed", completed), ("total", total),
                                                ("description", description)) if value is not None}
        self._progress.update(self._task, **fields)


class Phases:
    """Several phases of one command on one bar, in units each phase counts itself
    (a calibration's stops, say).

    A phase reports through :meth:`callback` as ``on_progress(done, total, what)``, its
    own count; the bar shows the phases before it at their final size, this one at
    what it says, and the phases not yet begun at their ``planned`` size, described
    as ``"PHASE: WHAT"``. A phase whose total grows while it runs (another iteration)
    grows the bar's.

    Parameters
    ----------
    bar : ProgressBar
    planned : dict of str to int
        Each phase's expected units, in the order they run.
    """

    def __init__(self, bar: ProgressBar, planned: dict[str, int]):
        self.bar = bar
        self._names = list(planned)
        self._sizes = dict(planned)
        self._done = dict.fromkeys(planned, 0)
        bar.update(0, total=sum(planned.values()))

    def callback(self, phase: str) -> Callable[[int, int, str], None]:
        """``on_progress(done, total, what)`` of ``phase``: ``done`` of its ``total`` units,
        ``what`` it is doing."""
        if phase not in self._sizes:
            raise ValueError(f"unknown phase {phase!r}; the phases are {', '.join(self._names)}")

        def on_progress(done: int, total: int, what: str) -> None:
            self._sizes[phase], self._done[phase] = total, done
            before = self._names[:self._names.index(phase)]
            for name in before:                   # a phase after them started: they are over
                self._done[name] = self._sizes[name]
            self.bar.update(sum(self._done.values()), total=sum(self._sizes.values()),
                            description=f"{phase}: {what}")

        return on_progress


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
        yield ProgressBar(None, None, total)
        return
    progress = Progress(SpinnerColumn(), TextColumn("[progress.description]{task.description}"), BarColumn(),
                        MofNCompleteColumn(), TextColumn("elapsed"), TimeElapsedColumn(), TextColumn("left"),
                        TimeRemainingColumn(), console=Console(file=stream), transient=True,
                        redirect_stdout=False)      # stdout is the command's: never drawn into the bar's stream
    with progress:
        yield ProgressBar(progress, progress.add_task(description, total=total), total)


def say_interrupted(command: str, text: str, stream: IO | None = None) -> int:
    """Print ``lbcb-om COMMAND: interrupted TEXT`` on one line of ``stream`` (stderr);
    :data:`EXIT_INTERRUPTED`."""
    print(f"lbcb-om {command}: interrupted {text}", file=sys.stderr if stream is None else stream, flush=True)
    return EXIT_INTERRUPTED
