"""The step journal: every completed step, durable, until the backend has stored it.

:meth:`StepJournal.append` returns a record's sequence number once it is on disk;
the backend stores it and calls :meth:`StepJournal.acknowledge`; after a reconnect
or a restart (``kill -9`` and power loss included) :meth:`StepJournal.unacknowledged`
delivers the rest again, in order: nothing acknowledged repeated, nothing lost.

Files in the journal directory:

- ``journal-<first seq, 12 digits>.jsonl``: segments, one line per record,
  ``<crc32 of payload, 8 lowercase hex> <payload>\\n``, the payload ASCII JSON
  ``{"seq": n, "time": unix seconds, "record": {...}}``. Seqs start at 1 and run
  without gaps across segments; the newest segment (maybe empty) takes appends.
- ``acked``: the highest acknowledged seq, in decimal (absent means 0), replaced
  atomically (write ``acked.tmp``, fsync, rename, fsync the directory).
- ``journal.lock``: held with ``flock`` while a journal is open; holds the pid.

Non-finite floats are written as Python's JSON extension tokens ``NaN``,
``Infinity`` and ``-Infinity`` (not strings, so a string ``"NaN"`` stays a string):
they round-trip exactly through :mod:`json`, but strict JSON parsers reject them.
Numpy arrays become lists, numpy scalars Python scalars, tuples lists; dict keys
must be strings.

An invalid last line of the newest segment is taken for a write torn by a crash
(an append that never returned): it is dropped and truncated away, with a warning,
on open. Any other invalid line, a gap in the numbering or a missing segment is
corruption: :class:`JournalCorruptError`, and nothing is changed on disk.
"""

from __future__ import annotations

import fcntl
import json
import logging
import operator
import os
import re
import threading
import time
import zlib
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SEGMENT_NAME = re.compile(r"journal-(\d{12})\.jsonl")
ACK_FILE = "acked"
LOCK_FILE = "journal.lock"


class JournalError(RuntimeError):
    """The journal cannot be used (closed, locked, or an earlier write failed)."""


class JournalCorruptError(JournalError):
    """The files on disk are inconsistent in a way a crash cannot produce."""


class JournalWriteError(JournalError):
    """An append failed and was undone: nothing was appended; it may be retried."""


class JournalLockedError(JournalError):
    """Another open journal (another worker) holds the directory."""


def _plain(value, where: str):
    """``value`` as plain JSON types, or TypeError naming the offending field."""
    if isinstance(value, dict):
        if bad := [key for key in value if not isinstance(key, str)]:
            raise TypeError(f"{where}: key {bad[0]!r} is not a str")
        return {key: _plain(item, f"{where}.{key}") for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item, f"{where}[{i}]") for i, item in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), where)
    if isinstance(value, np.generic):
        return _plain(value.item(), where)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{where}: {type(value).__name__} cannot be journalled")


def _encode(seq: int, stamp: float, record: dict) -> bytes:
    payload = json.dumps({"seq": seq, "time": stamp, "record": record},
                         separators=(",", ":")).encode("ascii")
    return b"%08x %s\n" % (zlib.crc32(payload), payload)


def _decode(line: bytes) -> dict | None:
    """The entry of one line (without its newline), or None if it is invalid."""
    head, _, payload = line.partition(b" ")
    if len(head) != 8 or head != b"%08x" % zlib.crc32(payload):
        return None
    try:
        entry = json.loads(payload)
    except ValueError:
        return None
    valid = isinstance(entry, dict) and set(entry) == {"seq", "time", "record"}
    return entry if valid and type(entry["seq"]) is int else None


def _read_segment(path: Path, first_seq: int, tail_may_be_torn: bool) -> tuple[list[dict], int]:
    """The entries of one segment and the byte length of its valid part.

    An invalid last line ends the valid part if ``tail_may_be_torn``; any other
    invalid line raises :class:`JournalCorruptError`.
    """
    lines = path.read_bytes().split(b"\n")
    unterminated = lines.pop()
    entries: list[dict] = []
    valid = 0
    for number, line in enumerate(lines, 1):
        entry = _decode(line)
        if entry is None:
            if tail_may_be_torn and number == len(lines) and not unterminated:
                return entries, valid
            raise JournalCorruptError(
                f"step journal {path}: line {number} fails its CRC or is malformed, and it is "
                "not the last line of the journal (corruption, not a torn write)")
        if entry["seq"] != first_seq + len(entries):
            raise JournalCorruptError(f"step journal {path}: line {number} has seq {entry['seq']}, "
                                      f"expected {first_seq + len(entries)}")
        entries.append(entry)
        valid += len(line) + 1
    if unterminated and not tail_may_be_torn:
        raise JournalCorruptError(f"step journal {path}: unterminated line {len(lines) + 1} "
                                  "in a segment that is not the newest")
    return entries, valid


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class StepJournal:
    """Append-only, crash-safe journal of completed steps (see the module docstring).

    Parameters
    ----------
    directory : Path
        Created if needed. One open journal per directory (:class:`JournalLockedError`).
    max_segment_records, max_segment_bytes : int
        A segment holding this many records, or that the next record would take
        beyond this size, is closed and a new one started. Closed segments whose
        records are all acknowledged are deleted.

    Notes
    -----
    Methods are serialised by a lock, so a loop thread may append while a channel
    thread acknowledges. An append whose write or fsync fails (disk full, I/O
    error) is undone (the segment is cut back to its last whole record) and
    raises :class:`JournalWriteError`: the journal stays usable and the same
    record can be appended again. Every method raises :class:`JournalError` once
    closed, or after a failure that could not be undone (reopen the journal: a
    torn record is then dropped).
    """

    def __init__(self, directory: Path, *, max_segment_records: int = 10_000,
                 max_segment_bytes: int = 64 * 2**20):
        if max_segment_records < 1 or max_segment_bytes < 1:
            raise ValueError("segment limits must be positive")
        self.directory = Path(directory)
        self._max_records, self._max_bytes = max_segment_records, max_segment_bytes
        self._mutex = threading.Lock()
        self._fd: int | None = None
        self._failure: str | None = None
        if not self.directory.is_dir():
            self.directory.mkdir(parents=True, exist_ok=True)
            _fsync_dir(self.directory.parent)
        self._lock_fd: int | None = self._take_lock()
        try:
            self._load()
        except BaseException:
            self.close()
            raise

    @property
    def last_seq(self) -> int:
        """Seq of the newest record (0 if none was ever appended)."""
        return self._last

    @property
    def acked_seq(self) -> int:
        """Highest seq the backend has acknowledged (0 if none)."""
        return self._acked

    @property
    def usable(self) -> bool:
        """Open, and no failure that only reopening clears."""
        return self._lock_fd is not None and not self._failure

    def reopen(self) -> StepJournal:
        """Close this journal and open its directory again (after a failure that
        could not be undone: a record whose fsync failed may be on disk, or not;
        :attr:`last_seq` of the new journal says which)."""
        self.close()
        return StepJournal(self.directory, max_segment_records=self._max_records,
                           max_segment_bytes=self._max_bytes)

    def append(self, record: dict) -> int:
        """Write ``record`` durably (fsync) and return its sequence number.

        Parameters
        ----------
        record : dict
            JSON-able values, numpy arrays and scalars included (see the module).

        Raises
        ------
        TypeError
            Not a dict of such values; nothing is appended.
        """
        if not isinstance(record, dict):
            raise TypeError(f"a journal record must be a dict, not {type(record).__name__}")
        plain = _plain(record, "record")
        with self._mutex:
            self._check_usable()
            seq = self._last + 1
            line = _encode(seq, time.time(), plain)
            try:
                if self._active_records and (self._active_records >= self._max_records or
                                             self._active_bytes + len(line) > self._max_bytes):
                    fd, self._fd = self._fd, self._create_segment(seq)
                    os.close(fd)
                    self._segments.append(seq)
                    self._active_records = self._active_bytes = 0
                    self._compact()
            except OSError as exc:
                self._failure = f"starting a segment at seq {seq} failed ({exc}); reopen the journal"
                raise JournalError(self._failure) from exc
            try:
                _write_all(self._fd, line)
                os.fsync(self._fd)
            except OSError as exc:
                self._undo_append(seq, exc)
            self._last = seq
            self._active_records += 1
            self._active_bytes += len(line)
            return seq

    def _undo_append(self, seq: int, exc: OSError) -> None:
        """Cut the segment back to its last whole record (a failed fsync leaves the
        page cache unknown: the record is written again, never trusted). The cut
        becomes durable with the next append's fsync; a crash before it leaves at
        most a torn last line, which opening drops."""
        try:
            os.ftruncate(self._fd, self._active_bytes)
        except OSError as undo:
            self._failure = (f"appending seq {seq} failed ({exc}) and could not be undone "
                             f"({undo}); reopen the journal")
            raise JournalError(self._failure) from exc
        raise JournalWriteError(f"appending seq {seq} failed ({exc}); nothing was appended") from exc

    def acknowledge(self, up_to_seq: int) -> None:
        """Record durably that the backend has stored every record up to ``up_to_seq``.

        Acknowledging the current :attr:`acked_seq` again does nothing.

        Raises
        ------
        ValueError
            Beyond :attr:`last_seq` or below :attr:`acked_seq`; nothing changes.
        """
        seq = operator.index(up_to_seq)
        with self._mutex:
            self._check_usable()
            if seq > self._last:
                raise ValueError(f"cannot acknowledge seq {seq}: the last appended is {self._last}")
            if seq < self._acked:
                raise ValueError(f"cannot acknowledge seq {seq}: already acknowledged up to "
                                 f"{self._acked} (acknowledgements never go backwards)")
            if seq == self._acked:
                return
            tmp = self.directory / (ACK_FILE + ".tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                _write_all(fd, b"%d\n" % seq)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.directory / ACK_FILE)
            _fsync_dir(self.directory)
            self._acked = seq
            self._compact()

    def unacknowledged(self) -> list[dict]:
        """Records after :attr:`acked_seq`, oldest first, read back from disk.

        Returns
        -------
        list of dict
            ``{"seq": int, "time": float, "record": dict}`` each.
        """
        with self._mutex:
            self._check_usable()
            out: list[dict] = []
            ends = self._segments[1:] + [self._last + 1]
            for first, end in zip(self._segments, ends):
                if end - 1 > self._acked:
                    entries, _ = _read_segment(self._path(first), first, tail_may_be_torn=False)
                    out.extend(e for e in entries if e["seq"] > self._acked)
            return out

    def close(self) -> None:
        """Close the segment and release the directory lock; idempotent."""
        with self._mutex:
            fds, self._fd, self._lock_fd = (self._fd, self._lock_fd), None, None
            for fd in filter(None, fds):
                os.close(fd)

    def __enter__(self) -> StepJournal:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _path(self, first_seq: int) -> Path:
        return self.directory / f"journal-{first_seq:012d}.jsonl"

    def _check_usable(self) -> None:
        if self._lock_fd is None:
            raise JournalError(f"step journal {self.directory} is closed")
        if self._failure:
            raise JournalError(f"step journal {self.directory}: {self._failure}")

    def _take_lock(self) -> int:
        path = self.directory / LOCK_FILE
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise JournalLockedError(
                f"step journal {self.directory} is already open (lock {path} held by pid "
                f"{holder}); only one control worker may use a journal directory") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, b"%d\n" % os.getpid(), 0)
        return fd

    def _load(self) -> None:
        ack_path = self.directory / ACK_FILE
        ack_text = ack_path.read_text("ascii") if ack_path.exists() else "0"
        if not ack_text.strip().isdigit():
            raise JournalCorruptError(f"step journal {ack_path}: not a sequence number: {ack_text!r}")
        self._acked = int(ack_text)
        firsts = sorted(int(m.group(1)) for p in self.directory.iterdir()
                        if (m := SEGMENT_NAME.fullmatch(p.name)))
        if not firsts:
            if self._acked:
                raise JournalCorruptError(f"step journal {self.directory}: acknowledged up to "
                                          f"{self._acked} but no segment file is left")
            os.close(self._create_segment(1))
            firsts = [1]
        if firsts[0] > self._acked + 1:
            raise JournalCorruptError(f"step journal {self.directory}: records {self._acked + 1} to "
                                      f"{firsts[0] - 1} are unacknowledged but missing")
        expected = firsts[0]
        for first in firsts:
            if first != expected:
                raise JournalCorruptError(f"step journal {self._path(first)}: starts at seq {first}, "
                                          f"expected {expected} (a segment is missing or overlaps)")
            entries, valid = _read_segment(self._path(first), first, first == firsts[-1])
            expected = first + len(entries)
        if self._acked > expected - 1:
            raise JournalCorruptError(f"step journal {self.directory}: acknowledged up to "
                                      f"{self._acked} but the last record is {expected - 1}")
        path = self._path(firsts[-1])
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        if valid < (size := os.fstat(self._fd).st_size):
            log.warning("step journal %s: dropping a torn last line (%d bytes after seq %d), "
                        "left by a crash during a write", path, size - valid, expected - 1)
            os.ftruncate(self._fd, valid)
            os.fsync(self._fd)
        self._segments, self._last = firsts, expected - 1
        self._active_records, self._active_bytes = len(entries), valid
        self._compact()

    def _create_segment(self, first_seq: int) -> int:
        fd = os.open(self._path(first_seq), os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        _fsync_dir(self.directory)
        return fd

    def _compact(self) -> None:
        """Delete closed segments whose records are all acknowledged, oldest first."""
        removed = False
        while len(self._segments) > 1 and self._segments[1] - 1 <= self._acked:
            self._path(self._segments[0]).unlink()
            self._segments.pop(0)
            removed = True
        if removed:
            _fsync_dir(self.directory)
