"""Step journal: numbering, acknowledgement, redelivery, crashes, corruption, rotation."""

from __future__ import annotations

import logging
import math
import os
import random
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from control_worker.worker import journal as journal_module
from control_worker.worker.journal import (JournalCorruptError, JournalError, JournalLockedError,
                                           JournalWriteError, StepJournal)

ROOT = Path(__file__).resolve().parents[2]


def segments(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.glob("journal-*.jsonl"))


def fill(journal: StepJournal, count: int) -> list[int]:
    return [journal.append({"n": journal.last_seq + 1, "x": [0.5] * 6}) for _ in range(count)]


def seqs(entries: list[dict]) -> list[int]:
    return [e["seq"] for e in entries]


def test_sequence_numbers_continue_after_reopen(tmp_path):
    with StepJournal(tmp_path / "j") as journal:
        assert (journal.last_seq, journal.acked_seq) == (0, 0)
        assert fill(journal, 3) == [1, 2, 3]
    with StepJournal(tmp_path / "j") as journal:
        assert journal.last_seq == 3
        assert fill(journal, 2) == [4, 5]
    with StepJournal(tmp_path / "j") as journal:
        assert seqs(journal.unacknowledged()) == [1, 2, 3, 4, 5]
        assert [e["record"]["n"] for e in journal.unacknowledged()] == [1, 2, 3, 4, 5]


def test_ack_persists_and_partial_ack_leaves_the_rest(tmp_path):
    with StepJournal(tmp_path) as journal:
        fill(journal, 6)
        journal.acknowledge(4)
        assert journal.acked_seq == 4
        assert seqs(journal.unacknowledged()) == [5, 6]
        journal.acknowledge(4)  # a repeated acknowledgement is harmless
    with StepJournal(tmp_path) as journal:
        assert (journal.acked_seq, journal.last_seq) == (4, 6)
        assert seqs(journal.unacknowledged()) == [5, 6]
        entry = journal.unacknowledged()[0]
        assert set(entry) == {"seq", "time", "record"}
        assert entry["record"] == {"n": 5, "x": [0.5] * 6}
        assert abs(entry["time"] - time.time()) < 60


def test_redelivery_after_reopen_repeats_nothing_acked_and_loses_nothing(tmp_path):
    """Random appends, acks and reopens against a model of what must be redelivered."""
    rng = random.Random(7)
    stored: dict[int, dict] = {}
    acked = 0
    journal = StepJournal(tmp_path, max_segment_records=4)
    for _ in range(300):
        op = rng.random()
        if op < 0.6:
            record = {"v": rng.random(), "tag": rng.choice(["a", "b"])}
            stored[journal.append(record)] = record
        elif op < 0.85 and journal.last_seq > acked:
            acked = rng.randint(acked + 1, journal.last_seq)
            journal.acknowledge(acked)
        else:
            journal.close()
            journal = StepJournal(tmp_path, max_segment_records=4)
        pending = journal.unacknowledged()
        assert seqs(pending) == list(range(acked + 1, len(stored) + 1))
        assert [e["record"] for e in pending] == [stored[s] for s in seqs(pending)]
    journal.close()
    assert acked > 0 and len(stored) > 100


CHILD = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np
    from control_worker.worker.journal import StepJournal

    journal = StepJournal(Path(sys.argv[1]), max_segment_records=25)
    while True:
        n = journal.last_seq + 1
        seq = journal.append({"n": n, "measured": np.arange(6.0) * n, "pad": "p" * 3000})
        print(seq, flush=True)
""")


def test_sigkill_while_appending_loses_no_confirmed_record(tmp_path):
    confirmed: list[int] = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for _ in range(3):  # kill, reopen in a new child, kill again
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], cwd=ROOT, env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        target = len(confirmed) + 60
        while len(confirmed) < target:
            line = child.stdout.readline()
            assert line, child.stderr.read().decode()
            confirmed.append(int(line))
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
        confirmed += [int(line) for line in child.stdout.read().split()]
        child.stdout.close()
        child.stderr.close()
        assert child.returncode == -signal.SIGKILL
        with StepJournal(tmp_path, max_segment_records=25) as journal:
            entries = journal.unacknowledged()
            assert seqs(entries) == list(range(1, journal.last_seq + 1))  # no gaps
            assert confirmed == list(range(1, confirmed[-1] + 1))
            assert journal.last_seq - confirmed[-1] in (0, 1)  # at most one unprinted
            assert all(e["record"]["n"] == e["seq"] for e in entries)
            assert entries[-1]["record"]["measured"] == [i * entries[-1]["seq"] for i in range(6)]
            confirmed = seqs(entries)
    assert len(segments(tmp_path)) > 5


def test_torn_last_line_is_dropped_and_truncated(tmp_path, caplog):
    with StepJournal(tmp_path) as journal:
        fill(journal, 3)
    path = tmp_path / segments(tmp_path)[-1]
    good = path.read_bytes()
    with open(path, "ab") as f:
        f.write(b'1a2b3c4d {"seq":4,"time":17')
    with caplog.at_level(logging.WARNING, logger=journal_module.__name__):
        with StepJournal(tmp_path) as journal:
            assert journal.last_seq == 3
            assert path.read_bytes() == good
            assert journal.append({"n": 4}) == 4
    assert "torn" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=journal_module.__name__):
        with StepJournal(tmp_path) as journal:
            assert seqs(journal.unacknowledged()) == [1, 2, 3, 4]
    assert caplog.text == ""


def test_complete_last_line_with_bad_crc_is_a_torn_write(tmp_path, caplog):
    with StepJournal(tmp_path) as journal:
        fill(journal, 2)
    path = tmp_path / segments(tmp_path)[-1]
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(lines[0] + lines[1].replace(b'"n":2', b'"n":7'))
    with caplog.at_level(logging.WARNING, logger=journal_module.__name__):
        with StepJournal(tmp_path) as journal:
            assert journal.last_seq == 1
    assert path.read_bytes() == lines[0]
    assert "torn" in caplog.text


def test_crc_mismatch_in_a_middle_line_is_corruption(tmp_path):
    with StepJournal(tmp_path) as journal:
        fill(journal, 3)
    path = tmp_path / segments(tmp_path)[-1]
    damaged = path.read_bytes().replace(b'"n":2', b'"n":8')  # still valid JSON: only the CRC catches it
    path.write_bytes(damaged)
    with pytest.raises(JournalCorruptError, match="line 2 fails its CRC.*not a torn write"):
        StepJournal(tmp_path)
    assert path.read_bytes() == damaged  # nothing truncated
    StepJournal(tmp_path / "other").close()  # the failed open released its lock
    with pytest.raises(JournalCorruptError):
        StepJournal(tmp_path)


def test_a_missing_line_is_a_gap(tmp_path):
    with StepJournal(tmp_path) as journal:
        fill(journal, 3)
    path = tmp_path / segments(tmp_path)[-1]
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(lines[0] + lines[2])
    with pytest.raises(JournalCorruptError, match="seq 3, expected 2"):
        StepJournal(tmp_path)


def test_ack_beyond_last_or_backwards_is_rejected(tmp_path):
    with StepJournal(tmp_path) as journal:
        fill(journal, 3)
        with pytest.raises(ValueError, match="last appended is 3"):
            journal.acknowledge(4)
        assert journal.acked_seq == 0
        journal.acknowledge(2)
        with pytest.raises(ValueError, match="backwards"):
            journal.acknowledge(1)
        with pytest.raises(TypeError):
            journal.acknowledge(2.0)
        assert journal.acked_seq == 2
    with StepJournal(tmp_path) as journal:
        assert journal.acked_seq == 2
        assert seqs(journal.unacknowledged()) == [3]


def test_rotation_and_compaction_keep_numbering(tmp_path):
    journal = StepJournal(tmp_path, max_segment_records=3)
    fill(journal, 10)
    assert segments(tmp_path) == [f"journal-{n:012d}.jsonl" for n in (1, 4, 7, 10)]
    journal.acknowledge(5)  # segment 1 is fully acknowledged, segment 4 is not
    assert segments(tmp_path)[0] == "journal-000000000004.jsonl"
    journal.acknowledge(6)
    assert segments(tmp_path)[0] == "journal-000000000007.jsonl"
    journal.close()
    journal = StepJournal(tmp_path, max_segment_records=3)
    assert (journal.acked_seq, journal.last_seq) == (6, 10)
    assert seqs(journal.unacknowledged()) == [7, 8, 9, 10]
    assert fill(journal, 3) == [11, 12, 13]
    journal.acknowledge(13)
    assert segments(tmp_path) == ["journal-000000000013.jsonl"]  # the newest is kept
    journal.close()
    with StepJournal(tmp_path, max_segment_records=3) as journal:
        assert (journal.acked_seq, journal.last_seq, journal.unacknowledged()) == (13, 13, [])
        assert journal.append({"n": 14}) == 14


def test_rotation_by_size(tmp_path):
    with StepJournal(tmp_path, max_segment_bytes=200) as journal:
        for _ in range(4):
            journal.append({"pad": "x" * 100})
        assert len(segments(tmp_path)) == 4
        assert all((tmp_path / name).stat().st_size < 200 for name in segments(tmp_path))
        assert seqs(journal.unacknowledged()) == [1, 2, 3, 4]


def test_crash_between_ack_and_delete_or_after_rotation_recovers(tmp_path):
    with StepJournal(tmp_path, max_segment_records=3) as journal:
        fill(journal, 9)
    (tmp_path / "acked").write_text("6\n")  # ack persisted, then a crash before deleting
    (tmp_path / "journal-000000000010.jsonl").touch()  # rotated, then a crash before writing
    with StepJournal(tmp_path, max_segment_records=3) as journal:
        assert segments(tmp_path) == ["journal-000000000007.jsonl", "journal-000000000010.jsonl"]
        assert (journal.acked_seq, journal.last_seq) == (6, 9)
        assert journal.append({"n": 10}) == 10
        assert seqs(journal.unacknowledged()) == [7, 8, 9, 10]


def test_missing_segment_or_ack_beyond_records_is_corruption(tmp_path):
    with StepJournal(tmp_path, max_segment_records=3) as journal:
        fill(journal, 9)
    (tmp_path / "acked").write_text("12\n")
    with pytest.raises(JournalCorruptError, match="acknowledged up to 12 but the last record is 9"):
        StepJournal(tmp_path)
    (tmp_path / "acked").write_text("1\n")
    (tmp_path / "journal-000000000004.jsonl").unlink()
    with pytest.raises(JournalCorruptError, match="starts at seq 7, expected 4"):
        StepJournal(tmp_path)
    (tmp_path / "journal-000000000001.jsonl").unlink()
    with pytest.raises(JournalCorruptError, match="records 2 to 6 are unacknowledged but missing"):
        StepJournal(tmp_path)
    for name in segments(tmp_path):
        (tmp_path / name).unlink()
    with pytest.raises(JournalCorruptError, match="no segment file is left"):
        StepJournal(tmp_path)
    (tmp_path / "acked").write_text("junk")
    with pytest.raises(JournalCorruptError, match="not a sequence number"):
        StepJournal(tmp_path)
    assert list(tmp_path.glob("journal-*")) == []  # a refused open changed nothing


def test_second_opener_gets_a_lock_error(tmp_path):
    first = StepJournal(tmp_path)
    with pytest.raises(JournalLockedError, match=f"already open .*pid {os.getpid()}"):
        StepJournal(tmp_path)
    fill(first, 1)
    first.close()
    with pytest.raises(JournalError, match="closed"):
        first.append({})
    with StepJournal(tmp_path) as second:
        assert second.last_seq == 1


def test_lock_holds_across_processes(tmp_path):
    with StepJournal(tmp_path):
        probe = subprocess.run(
            [sys.executable, "-c", "import sys; from control_worker.worker.journal import StepJournal;"
             " StepJournal(sys.argv[1])", str(tmp_path)],
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
    assert probe.returncode != 0
    assert "JournalLockedError" in probe.stderr and "already open" in probe.stderr


def test_non_finite_floats_and_numpy_round_trip(tmp_path):
    record = {"nan": math.nan, "inf": [math.inf, -math.inf, 1.5, -0.0], "s": "NaN",
              "f32": np.float32(np.nan), "arr": np.array([[np.nan, 2.0], [np.inf, 3.0]]),
              "i": np.int64(3), "b": np.bool_(True), "t": (1, "two")}
    with StepJournal(tmp_path) as journal:
        journal.append(record)
    raw = (tmp_path / segments(tmp_path)[0]).read_text()
    assert '"nan":NaN' in raw and "-Infinity" in raw and '"s":"NaN"' in raw
    with StepJournal(tmp_path) as journal:
        back = journal.unacknowledged()[0]["record"]
    assert math.isnan(back["nan"]) and math.isnan(back["f32"])
    assert back["inf"][:3] == [math.inf, -math.inf, 1.5]
    assert math.copysign(1.0, back["inf"][3]) == -1.0
    assert back["s"] == "NaN"
    assert math.isnan(back["arr"][0][0]) and back["arr"][0][1] == 2.0 and back["arr"][1] == [math.inf, 3.0]
    assert back["i"] == 3 and type(back["i"]) is int and back["b"] is True and back["t"] == [1, "two"]


def test_unjournalable_records_are_refused_and_nothing_appended(tmp_path):
    with StepJournal(tmp_path) as journal:
        with pytest.raises(TypeError, match="must be a dict"):
            journal.append([1, 2])
        with pytest.raises(TypeError, match="key 1 is not a str"):
            journal.append({"a": {1: 2.0}})
        with pytest.raises(TypeError, match=r"record\.a\[1\]: object"):
            journal.append({"a": [1, object()]})
        assert journal.last_seq == 0 and journal.unacknowledged() == []


def test_append_and_segment_creation_are_fsynced(tmp_path, monkeypatch):
    synced: list[str] = []
    real_fsync = os.fsync

    def spy(fd):
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    monkeypatch.setattr(journal_module.os, "fsync", spy)
    journal = StepJournal(tmp_path / "new", max_segment_records=1)
    assert synced.count("dir") >= 2  # the new directory's parent and the first segment's entry
    synced.clear()
    journal.append({})
    assert synced == ["file"]
    synced.clear()
    journal.append({})  # rotation: a new segment's directory entry, then the record
    assert synced == ["dir", "file"]
    synced.clear()
    journal.acknowledge(1)  # the ack file, its rename, the deletion of segment 1
    assert synced == ["file", "dir", "dir"]
    journal.close()


def test_a_failed_write_is_undone_and_the_same_record_appends_again(tmp_path, monkeypatch):
    journal = StepJournal(tmp_path)
    fill(journal, 1)
    real_fsync = journal_module.os.fsync

    def failing(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(journal_module.os, "fsync", failing)
    with pytest.raises(JournalWriteError, match="appending seq 2 failed"):
        journal.append({"n": 2})
    monkeypatch.setattr(journal_module.os, "fsync", real_fsync)
    assert journal.last_seq == 1
    assert journal.append({"n": 2}) == 2            # the retry takes the same seq
    journal.close()
    with StepJournal(tmp_path) as journal:         # one copy of it on disk, nothing torn
        assert [e["record"]["n"] for e in journal.unacknowledged()] == [1, 2]


def test_a_failed_write_that_cannot_be_undone_poisons_the_journal_until_reopened(tmp_path, monkeypatch):
    journal = StepJournal(tmp_path)
    fill(journal, 1)

    def failing(*args):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(journal_module.os, "fsync", failing)
    monkeypatch.setattr(journal_module.os, "ftruncate", failing)
    with pytest.raises(JournalError, match="appending seq 2 failed") as raised:
        journal.append({"n": 2})
    assert not isinstance(raised.value, JournalWriteError)
    monkeypatch.undo()
    with pytest.raises(JournalError, match="reopen"):
        journal.append({"n": 2})
    journal.close()
    with StepJournal(tmp_path) as journal:  # the unconfirmed record reached the page cache
        assert journal.last_seq == 2
