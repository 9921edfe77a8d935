"""The worker's link to its step journal: one thread that writes and acknowledges.

Completed steps are appended (fsyncs of tens of milliseconds: never on the loop
thread), announced to the clients once on disk, and redelivered to each new
client until acknowledged.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading

from control_worker.worker.channel import Client, CommandChannel, Request
from control_worker.worker.errors import CommandError
from control_worker.worker.journal import JournalError, StepJournal

log = logging.getLogger(__name__)


class Journaler(threading.Thread):
    """The journal's one user: appends completed steps, records acknowledgements.

    Both need fsyncs (tens of ms), so both run here, never on the loop thread.
    A record is announced (``step`` event) only once it is on disk. When an
    append fails (disk full, I/O error) the record stays in memory, with every
    later one, ``failure`` says why, and nothing is written until
    :meth:`retry` (the worker's ``fault_reset``): no step is lost, none is
    written out of order.

    A new client gets the unacknowledged steps here too (:meth:`redeliver`),
    and live ones only after them, so every client sees the seqs in order.
    """

    def __init__(self, journal: StepJournal):
        super().__init__(daemon=True, name="worker-journal")
        self.journal = journal
        self.channel: CommandChannel | None = None      # set before start()
        self._work: queue.SimpleQueue[tuple | None] = queue.SimpleQueue()
        self._unwritten: collections.deque[dict] = collections.deque()
        self._listeners: set[Client] = set()            # clients past their redelivery
        self._unserved: list[Client] = []               # redeliveries the journal could not read yet
        self.failure = ""               # why the last append failed ("" when all is written)

    @property
    def unwritten(self) -> int:
        """Completed steps held in memory, not yet on disk."""
        return len(self._unwritten)

    def put(self, record: dict) -> None:
        self._work.put(("record", record))

    def acknowledge(self, request: Request, up_to: int) -> None:
        """Record the backend's acknowledgement, then reply to ``request``."""
        self._work.put(("ack", request, up_to))

    def redeliver(self, client: Client) -> None:
        """Send ``client`` every unacknowledged step, then the live ones."""
        self._work.put(("redeliver", client))

    def retry(self) -> None:
        """Write the records kept in memory again (after the operator's reset).

        ``failure`` is cleared at once, so the loop does not take the old
        failure for a new one; a retry that fails sets it again.
        """
        self.failure = ""
        self._work.put(("retry",))

    def stop(self) -> None:
        self._work.put(None)

    def run(self) -> None:
        while (work := self._work.get()) is not None:
            try:
                self._do(work)
            except Exception as exc:  # noqa: BLE001 - the thread must not die: a fault, retried at reset
                self.failure = f"the step journal thread failed: {exc!r}"
                log.exception("%s", self.failure)

    def _do(self, work: tuple) -> None:
        if work[0] == "record":
            self._unwritten.append(work[1])
        elif work[0] == "ack":
            self._ack(*work[1:])
        elif work[0] == "redeliver":
            self._redeliver(work[1])
        elif not self.journal.usable:           # a retry, after a failure only reopening clears
            self._reopen()
        if not self.failure:
            self._write_unwritten()

    def _write_unwritten(self) -> None:
        while self._unwritten:
            record = self._unwritten[0]
            try:
                seq = self.journal.append(record)
            except (OSError, JournalError) as exc:
                self.failure = f"the step journal cannot write: {exc}"
                log.error("%s; %d step(s) kept in memory until fault_reset", self.failure,
                          len(self._unwritten))
                return
            self._unwritten.popleft()
            self._announce(seq, record)

    def _reopen(self) -> None:
        """Open the journal again; a record whose failed append reached the disk
        after all is taken as written (announced, not appended twice)."""
        before = self.journal.last_seq
        try:
            self.journal = self.journal.reopen()
        except (OSError, JournalError) as exc:
            self.failure = f"the step journal cannot be reopened: {exc}"
            log.error("%s", self.failure)
            return
        for seq in range(before + 1, self.journal.last_seq + 1):
            self._announce(seq, self._unwritten.popleft())
        unserved, self._unserved = self._unserved, []
        for client in unserved:
            self._redeliver(client)

    def _announce(self, seq: int, record: dict) -> None:
        self._listeners = {client for client in self._listeners if client.alive}
        for client in self._listeners:
            client.send({"event": "step", "data": {"seq": seq, "record": record}})

    def _redeliver(self, client: Client) -> None:
        try:
            entries = self.journal.unacknowledged()
        except (OSError, JournalError) as exc:
            log.error("cannot redeliver the unacknowledged steps yet (after fault_reset): %s", exc)
            self._unserved.append(client)
            return
        for entry in entries:
            client.send({"event": "step", "data": {"seq": entry["seq"], "record": entry["record"],
                                                   "redelivered": True}})
        self._listeners.add(client)

    def _ack(self, request: Request, up_to: int) -> None:
        try:
            self.journal.acknowledge(up_to)
        except ValueError as exc:
            self.channel.reply(request, error=CommandError("invalid-params", str(exc)))
        except (OSError, JournalError) as exc:
            self.channel.reply(request, error=CommandError("journal", f"acknowledgement not recorded: {exc}"))
        else:
            self.channel.reply(request, result={"acked_seq": self.journal.acked_seq})

