"""Shared-memory state: layout, seqlock, ring, cross-process use and cleanup."""

from __future__ import annotations

import itertools
import json
import os
import signal
import struct
import subprocess
import sys
import time
import uuid
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np
import pytest

from control_worker.worker.shared_state import (
    DEFAULT_RING_SIGNALS, LAYOUT_VERSION, MAGIC, SIGNALS, LayoutError, SegmentInUseError,
    SharedStateError, SharedStateReader, SharedStateWriter, SnapshotTimeoutError,
)

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

# A child process: `writer NAME CAPACITY` publishes counter i into every field
# and appends a sample per tick, at full speed, until SIGTERM (its handler calls
# close()); `exit NAME` creates a writer and exits without closing it; `reader
# NAME` prints one snapshot and the newest samples as JSON.
CHILD = r"""
import json, signal, sys
from control_worker.worker.shared_state import SharedStateReader, SharedStateWriter
mode, name = sys.argv[1], sys.argv[2]
if mode == "writer":
    writer = SharedStateWriter.create(name, capacity=int(sys.argv[3]))
    def on_term(signum, frame):
        writer.close()
        sys.exit(0)
    signal.signal(signal.SIGTERM, on_term)
    arrays = list(writer.values.values())
    writer.publish()
    print("ready", flush=True)
    i = 0
    while True:
        i += 1
        for a in arrays:
            a[...] = i
        writer.publish()
        writer.append_sample()
elif mode == "exit":
    writer = SharedStateWriter.create(name, capacity=10)
    writer.publish()
else:
    with SharedStateReader.attach(name) as reader:
        snap = reader.snapshot()
        got = reader.last(5)
        print(json.dumps({"time": snap["time"], "stroke": snap["stroke"].tolist(),
                          "phase": snap["phase"], "rows": got.rows.tolist(),
                          "alive": reader.writer_alive()}))
"""


def _shm_path(name: str) -> Path:
    return Path("/dev/shm") / name


def _child(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CHILD, *args], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def _start_writer(name: str, capacity: int = 60_000) -> subprocess.Popen:
    proc = _child("writer", name, str(capacity))
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        pytest.fail(f"writer child did not start: {line!r} {proc.stderr.read()}")
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)


def _raw(name: str) -> shared_memory.SharedMemory:
    """An untracked handle on an existing segment, for tampering."""
    shm = shared_memory.SharedMemory(name)
    resource_tracker.unregister(shm._name, "shared_memory")
    return shm


@pytest.fixture
def name():
    name = f"lbcb-test-{uuid.uuid4().hex[:12]}"
    yield name
    if _shm_path(name).exists():
        _shm_path(name).unlink()


@pytest.mark.parametrize("boxes", [1, 3])
def test_every_signal_round_trips_with_its_metadata(name, boxes):
    rng = np.random.default_rng(boxes)
    with SharedStateWriter.create(name, boxes=boxes, capacity=16) as writer, \
            SharedStateReader.attach(name) as reader:
        sent = {}
        for s in SIGNALS:
            shape = (boxes, *s.shape) if s.per_box else s.shape
            value = rng.integers(-1000, 1000, shape) if s.integer else rng.normal(size=shape)
            sent[s.name] = value
        writer.publish(sent)
        got = reader.snapshot()
        assert set(got) == {s.name for s in SIGNALS}
        for s in SIGNALS:
            assert np.shape(got[s.name]) == np.shape(sent[s.name]), s.name
            np.testing.assert_array_equal(got[s.name], sent[s.name], err_msg=s.name)
            if not s.shape and not s.per_box:
                assert isinstance(got[s.name], int if s.integer else float), s.name
            else:
                assert got[s.name].dtype == (np.int64 if s.integer else np.float64), s.name
            meta = reader.signals()[s.name]
            assert (meta.unit, meta.per_box, meta.integer) == (s.unit, s.per_box, s.integer)
            assert meta.shape == np.shape(sent[s.name])
        # a few signals by name: the same values, nothing else
        some = reader.snapshot(names=("phase", "measured_displacement", "time"))
        assert list(some) == ["phase", "measured_displacement", "time"]
        for signal in some:
            np.testing.assert_array_equal(some[signal], sent[signal], err_msg=signal)
            assert type(some[signal]) is type(got[signal]), signal
        with pytest.raises(KeyError):
            reader.snapshot(names=("no-such-signal",))
        assert reader.signals() == writer.signals()
        assert reader.ring_signals() == writer.ring_signals()
        assert tuple(reader.ring_signals()) == DEFAULT_RING_SIGNALS
        assert reader.sample_size == 2 + boxes * 30 and reader.boxes == boxes
        spans = sorted((m.offset, m.offset + 8 * m.size) for m in reader.signals().values())
        assert spans[0][0] == 0 and all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
        writer.append_sample()
        row = reader.unpack(reader.last(1).rows)
        np.testing.assert_array_equal(row["force"][0], sent["force"])
        np.testing.assert_array_equal(row["time"][0], sent["time"])


def test_header_is_self_describing(name):
    with SharedStateWriter.create(name, boxes=2, capacity=100) as writer:
        writer.publish()
        writer.publish()
        writer.append_sample()
        raw = _raw(name)
        header = bytes(raw.buf[:96])
        raw.close()
    magic, version, header_size, pid, beat, seq, index = struct.unpack_from("<8sIIqQQQ", header)
    boxes, n_sig, n_ring, width, capacity = struct.unpack_from("<IIIIQ", header, 48)
    assert (magic, version, pid, beat, seq, index) == (MAGIC, LAYOUT_VERSION, os.getpid(), 2, 4, 1)
    assert header_size % 64 == 0 and header_size >= 128 + 64 * (n_sig + n_ring)
    assert (boxes, n_sig, n_ring, width, capacity) == (2, len(SIGNALS), 7, 62, 100)


def test_per_box_values_need_every_box_when_there_are_several(name):
    with SharedStateWriter.create(name, boxes=2, capacity=4) as writer:
        with pytest.raises(ValueError, match="stroke"):
            writer.publish({"stroke": np.ones(6)})
        writer.values["stroke"][1] = np.arange(6)
        writer.publish({"time": 2.0})
        with SharedStateReader.attach(name) as reader:
            np.testing.assert_array_equal(reader.snapshot()["stroke"], [np.zeros(6), np.arange(6)])


def test_ring_wraps_reports_lost_samples_and_last(name):
    with SharedStateWriter.create(name, capacity=10, ring_signals=["time", "stroke"]) as writer, \
            SharedStateReader.attach(name) as reader:
        empty = reader.samples_since(0)
        assert (empty.next_index, empty.rows.shape, empty.lost) == (0, (0, 7), 0)
        for i in range(25):
            writer.append_sample([i, *range(i, i + 6)])
        k, rows, lost = reader.samples_since(0)
        assert (k, lost) == (25, 15) and rows[:, 0].tolist() == list(range(15, 25))
        k, rows, lost = reader.samples_since(18)              # slots 7 .. 10, 0 .. 2
        assert (k, lost) == (25, 0) and rows[:, 0].tolist() == list(range(18, 25))
        np.testing.assert_array_equal(rows[:, 1:], rows[:, :1] + np.arange(6))
        assert reader.samples_since(25).rows.shape == (0, 7)
        assert reader.last(3).rows[:, 0].tolist() == [22, 23, 24]
        assert reader.last(100).rows[:, 0].tolist() == list(range(15, 25))
        writer.values["time"][...] = 99.0
        writer.append_sample()
        assert reader.samples_since(25).rows[0, 0] == 99.0
        with pytest.raises(ValueError, match="ahead"):
            reader.samples_since(27)


def test_reader_process_sees_the_data_and_leaves_the_segment(name):
    with SharedStateWriter.create(name, capacity=50) as writer:
        for i in range(8):
            writer.values["stroke"][0] = np.arange(6) * 1e-3 + i
            writer.publish({"time": i * 1e-3, "phase": 3})
            writer.append_sample()
        out, err = _child("reader", name).communicate(timeout=30)
        got = json.loads(out)
        assert got["time"] == pytest.approx(7e-3) and got["phase"] == 3 and got["alive"]
        np.testing.assert_allclose(got["stroke"], [np.arange(6) * 1e-3 + 7])
        assert [r[0] for r in got["rows"]] == pytest.approx([3e-3, 4e-3, 5e-3, 6e-3, 7e-3])
        assert "leaked" not in err and "Traceback" not in err
        assert _shm_path(name).exists(), "the reader's exit removed the writer's segment"
        with SharedStateReader.attach(name) as again:
            assert again.snapshot()["time"] == pytest.approx(7e-3)
    assert not _shm_path(name).exists()


def test_snapshots_are_never_torn_under_a_full_speed_writer(name):
    proc = _start_writer(name)
    try:
        with SharedStateReader.attach(name) as reader:
            # Until 1000 distinct publications were read: a loaded machine takes longer, it
            # does not make the check weaker (the deadline only ends a writer that stalled).
            seen, end = set(), time.monotonic() + 60.0
            while len(seen) <= 1000 and time.monotonic() < end:
                snap = reader.snapshot()
                values = np.concatenate([np.ravel(v) for v in snap.values()])
                assert np.all(values == values[0]), f"torn snapshot: {np.unique(values)}"
                seen.add(values[0])
            assert len(seen) > 1000, "the writer hardly published"
            assert reader.writer_alive()
    finally:
        _stop(proc)


def test_ring_rows_are_never_torn_and_overruns_are_counted(name):
    capacity = 64
    proc = _start_writer(name, capacity)
    try:
        with SharedStateReader.attach(name) as reader:
            # 1000 reads (~1.5 s unloaded), an overrun seen and 1000 rows read: a loaded machine
            # takes longer (the deadline only ends a writer that stalled).
            k, total_lost, rows_seen, end = 0, 0, 0, time.monotonic() + 60.0
            for n in itertools.count():
                if (n >= 1000 and total_lost > 0 and rows_seen > 1000) or time.monotonic() > end:
                    break
                start = k
                k, rows, lost = reader.samples_since(k)
                # sample j carries the writer's counter j + 1 in every column
                expected = np.arange(start + lost, k) + 1
                assert len(rows) == k - start - lost and lost >= 0
                np.testing.assert_array_equal(rows, np.repeat(expected[:, None], rows.shape[1], 1))
                total_lost, rows_seen = total_lost + lost, rows_seen + len(rows)
                newest = reader.last(capacity)
                assert len(newest.rows) + newest.lost <= capacity
                col = newest.rows[:, 0]
                np.testing.assert_array_equal(newest.rows, np.repeat(col[:, None], rows.shape[1], 1))
                np.testing.assert_array_equal(col, np.arange(newest.next_index - len(col),
                                                             newest.next_index) + 1)
                if n % 5 == 0:
                    time.sleep(0.002)                         # fall behind on purpose
            assert total_lost > 0 and rows_seen > 1000
            assert total_lost + rows_seen == k
    finally:
        _stop(proc)


def test_a_writer_process_exiting_without_close_leaves_no_segment(name):
    out, err = _child("exit", name).communicate(timeout=30)
    assert "Traceback" not in err, err
    assert not _shm_path(name).exists()


def test_sigterm_of_a_writer_leaves_no_segment(name):
    proc = _start_writer(name)
    assert _shm_path(name).exists()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0, proc.stderr.read()
    assert not _shm_path(name).exists()
    assert "leaked" not in proc.stderr.read()


def test_create_reclaims_the_segment_of_a_killed_writer(name):
    proc = _start_writer(name)
    proc.kill()
    stat = Path(f"/proc/{proc.pid}/stat")
    while stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z":
        time.sleep(0.01)                                      # dead but not reaped: a zombie
    assert _shm_path(name).exists(), "a SIGKILLed writer leaves its segment for the next create()"
    with SharedStateReader.attach(name) as stale:
        assert not stale.writer_alive()
    with SharedStateWriter.create(name, capacity=8) as writer:
        proc.wait(timeout=10)
        writer.publish({"time": 1.0})
        with SharedStateReader.attach(name) as reader:
            assert reader.capacity == 8 and reader.snapshot()["time"] == 1.0
            assert reader.writer_alive()
    assert not _shm_path(name).exists()


def test_create_refuses_a_live_writer_or_a_foreign_segment(name):
    with SharedStateWriter.create(name, capacity=8):
        with pytest.raises(SegmentInUseError, match=str(os.getpid())):
            SharedStateWriter.create(name)
    foreign = shared_memory.SharedMemory(name, create=True, size=4096)
    try:
        with pytest.raises(LayoutError, match="not an LBCB"):
            SharedStateWriter.create(name)
        with pytest.raises(LayoutError, match="not an LBCB"):
            SharedStateReader.attach(name)
    finally:
        foreign.close()
        foreign.unlink()


def test_attaching_to_another_layout_version_raises(name):
    with SharedStateWriter.create(name, capacity=8):
        raw = _raw(name)
        struct.pack_into("<I", raw.buf, 8, LAYOUT_VERSION + 1)
        with pytest.raises(LayoutError, match=f"layout version {LAYOUT_VERSION + 1}"):
            SharedStateReader.attach(name)
        struct.pack_into("<I", raw.buf, 8, LAYOUT_VERSION)
        struct.pack_into("<Q", raw.buf, 64, 10**9)            # capacity beyond the segment
        with pytest.raises(LayoutError, match="inconsistent"):
            SharedStateReader.attach(name)
        struct.pack_into("<Q", raw.buf, 64, 8)
        struct.pack_into("<I", raw.buf, 52, 10**6)            # tables beyond the header
        with pytest.raises(LayoutError, match="inconsistent"):
            SharedStateReader.attach(name)
        raw.close()
    with pytest.raises(FileNotFoundError):
        SharedStateReader.attach(name)


def test_close_unlinks_and_readers_keep_the_last_state(name):
    writer = SharedStateWriter.create(name, capacity=8)
    reader = SharedStateReader.attach(name)
    writer.publish({"time": 4.0})
    assert reader.writer_alive()
    writer.close()
    writer.close()
    assert not _shm_path(name).exists()
    assert not reader.writer_alive()
    assert reader.snapshot()["time"] == 4.0
    with pytest.raises(SharedStateError, match="closed"):
        writer.publish()
    reader.close()
    reader.close()


def test_a_closed_reader_says_so_instead_of_failing_on_a_dropped_view(name):
    # A reader another thread closed (the telemetry hub re-attaching after a worker restart)
    # is still in the hands of whoever took it: they are told it is closed, in words.
    with SharedStateWriter.create(name, capacity=8) as writer:
        reader = SharedStateReader.attach(name)
        writer.publish({"time": 1.0})
        reader.close()
        assert not reader.writer_alive()
        for read in (reader.snapshot, reader.snapshot_array, lambda: reader.last(1), lambda: reader.samples_since(0)):
            with pytest.raises(SharedStateError, match="reader is closed"):
                read()


def test_writer_alive_follows_the_heartbeat(name):
    with SharedStateWriter.create(name, capacity=8) as writer, \
            SharedStateReader.attach(name) as reader:
        assert reader.writer_alive(timeout_s=10.0)            # counted from attach: just now
        time.sleep(0.1)
        assert not reader.writer_alive(timeout_s=0.05)        # 0.1 s without a beat, at least
        writer.publish()
        assert reader.writer_alive(timeout_s=0.05) and reader.heartbeat == 1


def test_a_sequence_left_odd_times_out_clearly(name):
    with SharedStateWriter.create(name, capacity=8), SharedStateReader.attach(name) as reader:
        raw = _raw(name)
        struct.pack_into("<Q", raw.buf, 32, 7)                # writer died mid-copy
        raw.close()
        with pytest.raises(SnapshotTimeoutError, match="stalled or died"):
            reader.snapshot(timeout_s=0.05)
