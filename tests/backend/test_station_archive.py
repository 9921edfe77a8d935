"""The archive of a station run: every box's steps and continuous data, per box or together,
and exports that hold every box; the migration that gave steps and samples their box."""

from __future__ import annotations

import csv
import io
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from sqlalchemy import inspect, select, text

from api_fixtures import running_app, wait_until
from backend.core.config import Settings
from backend.db.models import STATION_BOXES, Event
from backend.db.session import current_revision, downgrade, head_revision, make_engine, upgrade_to_head
from backend.runtime.archive import SampleArchive, on_stride, store_chunk
from backend.runtime.station import install_station
from backend.runtime.step_store import StepStore
from backend.services import runs, samples, steps, users
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from control_worker.station.config import StationConfig
from database_choice import copy_of
from storage_fixtures import journal_entry, migrated, open_session


@pytest.fixture(scope="module")
def migrated_file(tmp_path_factory):
    url = migrated(tmp_path_factory.mktemp("station-db") / "template.sqlite3")
    session, engine = open_session(url)
    with session:
        users.ensure_first_admin(session, ADMIN_PASSWORD)
    engine.dispose()            # the last connection checkpoints the WAL into the file
    return url


@pytest.fixture
def station(migrated_file, tmp_path):
    """A session on a fresh copy of the database and an open run in it."""
    session, engine = open_session(copy_of(migrated_file, tmp_path / "db.sqlite3"))
    admin = users.get_by_username(session, "admin")
    yield session, runs.start_run(session, admin, {}, specimen_name="two-box frame")
    session.close()
    engine.dispose()


def station_entry(seq: int, station_step: int | None, kind: str = "step") -> dict:
    """A journal entry of a box's worker; its record part of station step ``station_step``."""
    entry = journal_entry(seq, kind=kind)
    if station_step is not None:
        entry["record"]["station_step"] = station_step
    return entry


class _Writer:
    """The commit writer's interface, running each job at once on one session."""

    def __init__(self, session):
        self.session = session

    def submit(self, work, linger_s: float = 0.0):
        from concurrent.futures import Future

        future = Future()
        future.set_result(work(self.session))
        self.session.commit()
        return future


class _Borrowed:
    """A sessionmaker's session as a context manager that leaves the session open."""

    def __init__(self, session):
        self.session = session

    def __enter__(self):
        return self.session

    def __exit__(self, *exc):
        return False


# ---- the migration ---------------------------------------------------------------------------------
def test_rows_from_before_the_boxes_are_box_a_and_going_down_refuses_other_boxes(tmp_path):
    url = migrated(tmp_path / "db.sqlite3")
    session, engine = open_session(url)
    with session:
        users.ensure_first_admin(session, ADMIN_PASSWORD)
        run = runs.start_run(session, users.get_by_username(session, "admin"), {})
        assert steps.store_journal_entry(session, run.id, journal_entry(1))
        assert steps.store_journal_entry(session, run.id, journal_entry(2))
        samples.append_chunk(session, run.id, 0.0, 0.9, ["time", "x"], np.c_[np.arange(10) * 0.1, np.ones(10)])
    engine.dispose()
    downgrade(url, "0006")                               # box A's rows only: the one-box schema holds them
    engine = make_engine(url)
    with engine.connect() as connection:
        for table in ("steps", "sample_chunks"):
            assert "box" not in {c["name"] for c in inspect(connection).get_columns(table)}
        assert connection.execute(text("SELECT count(*) FROM steps")).scalar() == 2
    engine.dispose()

    upgrade_to_head(url)
    assert current_revision(url) == head_revision()
    session, engine = open_session(url)
    with session:
        page = steps.list_steps(session, run.id)
        assert [(s.box, s.station_step, s.step, s.journal_seq) for s in page.items] == [
            ("A", None, 1, 1), ("A", None, 2, 2)]
        assert samples.sampled_boxes(session, run.id) == ["A"] == page.boxes
        assert steps.store_journal_entry(session, run.id, journal_entry(1), box="B")     # B's own seq 1
    engine.dispose()
    with pytest.raises(RuntimeError, match="1 steps and 0 sample chunks belong to box B or C"):
        downgrade(url, "0006")
    # Nothing below 0007 changed: PostgreSQL rolls the whole downgrade back; SQLite keeps the
    # later revisions' downgrades done (no rows lost), and the upgrade brings them back.
    assert current_revision(url) in (head_revision(), "0007")
    upgrade_to_head(url)
    session, engine = open_session(url)
    with session:
        assert [s.box for s in steps.list_steps(session, run.id).items] == ["A", "A", "B"]
    engine.dispose()


def test_the_database_refuses_a_box_outside_the_station(station):
    session, run = station
    steps.store_journal_entry(session, run.id, journal_entry(1))
    with pytest.raises(Exception, match="CHECK constraint failed|violates check constraint"):
        session.execute(text("UPDATE steps SET box = 'D'"))
    session.rollback()
    for bad in ("D", "a", ""):
        with pytest.raises(ValueError, match="expected one of A, B, C"):
            steps.store_journal_entry(session, run.id, journal_entry(2), box=bad)
        with pytest.raises(ValueError, match="expected one of A, B, C"):
            samples.append_chunk(session, run.id, 0.0, 1.0, ["time", "x"], [[0.0, 1.0]], box=bad)
    assert steps.count_steps(session, run.id) == 1 and samples.sampled_boxes(session, run.id) == []


# ---- steps -----------------------------------------------------------------------------------------
def test_each_box_has_its_own_journal_seqs_and_step_numbers(station):
    session, run = station
    # Both boxes' workers journal their seq 1, worker step 1.
    assert steps.store_journal_entry(session, run.id, station_entry(1, 1), box="A")
    assert steps.store_journal_entry(session, run.id, station_entry(1, 1), box="B")
    assert not steps.store_journal_entry(session, run.id, {**station_entry(1, 1), "redelivered": True}, box="B")
    assert not steps.store_journal_entry(session, run.id, station_entry(1, 1), box="A")
    assert steps.store_journal_entry(session, run.id, station_entry(2, None), box="A")    # A alone
    assert steps.store_journal_entry(session, run.id, station_entry(2, 2), box="B")
    assert steps.store_journal_entry(session, run.id, station_entry(3, 2), box="A")
    everything = steps.list_steps(session, run.id)
    assert [(s.box, s.journal_seq, s.step, s.worker_step, s.station_step) for s in everything.items] == [
        ("A", 1, 1, 1, 1), ("B", 1, 1, 1, 1), ("A", 2, 2, 2, None), ("B", 2, 2, 2, 2), ("A", 3, 3, 3, 2)]
    assert (everything.total, everything.boxes) == (5, ["A", "B"])
    of_b = steps.list_steps(session, run.id, box="B", offset=1, limit=5)
    assert [(s.box, s.step) for s in of_b.items] == [("B", 2)] and of_b.total == 2
    assert steps.list_steps(session, run.id, box="C").total == 0
    with pytest.raises(ValueError):
        steps.list_steps(session, run.id, box="D")
    # The records of the boxes of one station step share its number.
    by_station_step = {}
    for s in everything.items:
        by_station_step.setdefault(s.station_step, []).append(s.box)
    assert by_station_step == {1: ["A", "B"], None: ["A"], 2: ["B", "A"]}


@pytest.mark.parametrize("bad", [0, -3, "2", 1.5, True])
def test_a_bad_station_step_is_refused(station, bad):
    session, run = station
    entry = journal_entry(1)
    entry["record"]["station_step"] = bad
    with pytest.raises(steps.InvalidJournalEntry, match="station_step"):
        steps.store_journal_entry(session, run.id, entry, box="B")
    assert steps.count_steps(session, run.id) == 0


def test_the_step_store_stores_its_boxs_entries_and_their_station_step(station):
    session, run = station
    for box in ("A", "B"):
        StepStore(_Writer(session), dict, lambda: 0.0, box_id=box)(station_entry(1, 7))
    StepStore(_Writer(session), dict, lambda: 0.0, box_id="B")({"seq": 2, "record": {"kind": "function"}})
    assert [(s.box, s.journal_seq, s.station_step) for s in steps.list_steps(session, run.id).items] == [
        ("A", 1, 7), ("B", 1, 7)]
    rejected = session.execute(select(Event.message, Event.data).where(Event.kind == "journal-rejected")).one()
    assert rejected.message.startswith("box B's journal entry 2: ") and rejected.data["box"] == "B"
    with pytest.raises(ValueError, match="box 'D'"):
        StepStore(_Writer(session), dict, lambda: 0.0, box_id="D")


def _two_box_run(session, run) -> None:
    """Station steps 1 and 2 on boxes A and B (B's second a mixed step), then a step of A's alone."""
    steps.store_journal_entry(session, run.id, station_entry(1, 1), box="A")
    steps.store_journal_entry(session, run.id, station_entry(1, 1), box="B")
    steps.store_journal_entry(session, run.id, station_entry(2, 2), box="A")
    steps.store_journal_entry(session, run.id, station_entry(2, 2, kind="mixed-step"), box="B")
    steps.store_journal_entry(session, run.id, station_entry(3, None), box="A")


def test_the_steps_exports_hold_every_box(station):
    session, run = station
    _two_box_run(session, run)
    rows = list(csv.reader(io.StringIO(steps.export_csv(session, run.id))))
    assert rows[0] == list(steps.CSV_COLUMNS + steps.STATION_CSV_COLUMNS)
    box, station_step, step = (rows[0].index(name) for name in ("Box", "Station Step", "Step"))
    assert [(r[box], r[station_step], r[step]) for r in rows[1:]] == [
        ("A", "1", "1"), ("B", "1", "1"), ("A", "2", "2"), ("B", "2", "2"), ("A", "", "3")]
    mixed = rows[4]
    assert float(mixed[rows[0].index("Command Dx [m]")]) == journal_entry(2, kind="mixed-step")["record"]["command"][0]
    document = json.loads(steps.export_json(session, run.id), parse_constant=pytest.fail)
    assert document["run"]["boxes"] == ["A", "B"]
    assert [(s["box"], s["seq"], s["step"], s["station_step"]) for s in document["steps"]] == [
        ("A", 1, 1, 1), ("B", 1, 1, 1), ("A", 2, 2, 2), ("B", 2, 2, 2), ("A", 3, 3, None)]
    assert document["steps"][3]["record"]["kind"] == "mixed-step"
    assert document["units"] == steps.RECORD_UNITS


def test_a_one_box_runs_steps_export_keeps_the_original_columns(station):
    session, run = station
    steps.store_journal_entry(session, run.id, journal_entry(1))
    assert next(csv.reader(io.StringIO(steps.export_csv(session, run.id)))) == list(steps.CSV_COLUMNS)
    document = json.loads(steps.export_json(session, run.id))
    assert document["run"]["boxes"] == ["A"]
    assert [(s["box"], s["station_step"]) for s in document["steps"]] == [("A", None)]


# ---- continuous data -------------------------------------------------------------------------------
TICK_S = 0.01


def _append(session, run, box: str, ticks: np.ndarray, columns: list[str], chunk_ticks: int) -> np.ndarray:
    """Rows of ``box`` at station ticks ``ticks`` (each column a function of box and tick),
    appended in chunks of ``chunk_ticks``; the rows."""
    time = ticks * TICK_S
    rows = np.c_[time, *[np.sin(time * (i + 1)) + STATION_BOXES.index(box) for i in range(len(columns) - 1)]]
    for start in range(0, len(rows), chunk_ticks):
        block = rows[start:start + chunk_ticks]
        samples.append_chunk(session, run.id, block[0, 0], block[-1, 0], columns, block, box=box)
    return rows


def test_a_box_is_queried_as_a_one_box_run_and_the_boxes_together_on_one_time_axis(station):
    session, run = station
    a = _append(session, run, "A", np.arange(0, 300), ["time", "stroke.X1", "force.X1"], 100)
    # B started later, its passes cut elsewhere, and it missed tick 150.
    b = _append(session, run, "B", np.r_[20:150, 151:300], ["time", "stroke.X1", "force.X1"], 37)
    alone = samples.query(session, run.id, -math.inf, math.inf, max_points=10_000, box="B")
    assert alone.columns == ["time", "stroke.X1", "force.X1"] and alone.decimation == "none"
    np.testing.assert_allclose(alone.rows, b, atol=1e-6)

    together = samples.query(session, run.id, -math.inf, math.inf, max_points=10_000)
    assert together.columns == ["time", "A.stroke.X1", "A.force.X1", "B.stroke.X1", "B.force.X1"]
    assert [samples.column_unit(c) for c in together.columns] == ["s", "m", "N", "m", "N"]
    assert len(together.rows) == 300                                 # one row an instant
    np.testing.assert_allclose(together.rows[:, :3], a, atol=1e-6)
    has_b = ~np.isnan(together.rows[:, 3])
    assert np.flatnonzero(~has_b).tolist() == [*range(20), 150]      # before B started, and its lost tick
    np.testing.assert_allclose(together.rows[has_b][:, 3:], b[:, 1:], atol=1e-6)

    window = samples.query(session, run.id, 1.0, 1.2, max_points=10_000)
    assert window.rows[:, 0] == pytest.approx(np.arange(100, 121) * TICK_S)
    for method in ("minmax", "stride"):
        decimated = samples.query(session, run.id, -math.inf, math.inf, max_points=50, method=method)
        assert 2 <= len(decimated.rows) <= 50 and decimated.decimation == method
        assert np.all(np.diff(decimated.rows[:, 0]) >= 0)
    peaks = samples.query(session, run.id, -math.inf, math.inf, max_points=50)
    assert np.nanmax(peaks.rows[:, 3]) == pytest.approx(b[:, 1].max(), abs=1e-6)   # the envelope keeps B's peak


def test_boxes_joined_are_strided_by_their_joined_rows(station):
    session, run = station
    for box in ("A", "B"):
        _append(session, run, box, np.arange(0, 200), ["time", "x"], 30)
    every = samples.query(session, run.id, -math.inf, math.inf, max_points=250, method="stride")
    assert every.rows.shape == (200, 3) and every.decimation == "none"      # 400 rows stored, 200 instants
    halved = samples.query(session, run.id, -math.inf, math.inf, max_points=150, method="stride")
    assert halved.decimation == "stride" and halved.rows[:, 0] == pytest.approx(np.arange(0, 200, 2) * TICK_S)
    streamed = list(csv.reader(io.StringIO("".join(samples.csv_text(session, run.id, -math.inf, math.inf,
                                                                       max_points=250)))))
    assert len(streamed) == 201


def test_boxes_joined_match_a_join_of_all_their_rows(station):
    session, run = station
    rng = np.random.default_rng(7)
    rows = {}
    for box, chunk in (("A", 13), ("B", 50), ("C", 7)):
        ticks = np.sort(rng.choice(400, size=300, replace=False))
        rows[box] = _append(session, run, box, ticks, ["time", "x"], chunk)
    together = samples.query(session, run.id, -math.inf, math.inf, max_points=10_000)
    instants = np.unique(np.round(np.concatenate([r[:, 0] for r in rows.values()]) / TICK_S))
    expected = np.full((len(instants), 4), np.nan)
    expected[:, 0] = instants * TICK_S
    for i, box in enumerate(("A", "B", "C")):
        expected[np.searchsorted(instants, np.round(rows[box][:, 0] / TICK_S)), i + 1] = rows[box][:, 1]
    np.testing.assert_allclose(together.rows, expected, atol=1e-6)


def test_a_one_box_runs_samples_keep_their_columns(station):
    session, run = station
    _append(session, run, "A", np.arange(10), ["time", "x"], 4)
    assert samples.query(session, run.id, -math.inf, math.inf).columns == ["time", "x"]
    assert samples.query(session, run.id, 5.0, 6.0).columns == ["time", "x"]           # an empty window too
    assert samples.query(session, run.id, -math.inf, math.inf, box="B").columns == []  # no samples of B


def test_the_samples_csv_holds_every_box_and_is_made_as_it_is_sent(station, monkeypatch):
    session, run = station
    _append(session, run, "A", np.arange(0, 200), ["time", "stroke.X1"], 20)
    _append(session, run, "B", np.arange(0, 200), ["time", "stroke.X1"], 20)
    decoded = []
    decode = samples._decode
    monkeypatch.setattr(samples, "_decode", lambda blob, meta: decoded.append(meta.id) or decode(blob, meta))
    pieces = samples.csv_text(session, run.id, -math.inf, math.inf, max_points=1000, method="stride")
    assert next(pieces) == "time [s],A.stroke.X1 [m],B.stroke.X1 [m]\n" and decoded == []
    next(pieces)
    assert len(decoded) <= 4                                     # a chunk or two of each box, not all 20
    table = list(csv.reader(io.StringIO("time\n" + "".join(pieces))))[1:]
    assert len(decoded) == 20
    whole = samples.query(session, run.id, -math.inf, math.inf, max_points=1000, method="stride")
    every = list(csv.reader(io.StringIO("".join(samples.csv_text(session, run.id, -math.inf, math.inf,
                                                                    max_points=1000)))))
    assert len(every) == 201 and [float(v) for v in every[-1]] == pytest.approx(whole.rows[-1].tolist())
    assert all(len(row) == 3 for row in table)
    with pytest.raises(samples.InvalidQuery):
        samples.csv_text(session, run.id, 2.0, 1.0)
    b_only = "".join(samples.csv_text(session, run.id, -math.inf, math.inf, box="B", method="minmax"))
    assert b_only.startswith("time [s],stroke.X1 [m]\n") and len(b_only.splitlines()) == 201


class _Ring:
    """A box's sample ring as the archive reads it: ``time`` (the station's clock on a
    1 ms tick, each tick woken up to 0.4 ms late) and ``x``, from ring index 0 at tick
    ``first_tick``."""

    def __init__(self, first_tick: int, count: int, seed: int):
        time = (first_tick + np.arange(count)) * 1e-3 + np.random.default_rng(seed).uniform(0, 0.4e-3, count)
        self.rows = np.c_[time, np.cos(time)]
        self.write_index = count

    def samples_since(self, index: int):
        return SimpleNamespace(rows=self.rows[index:], next_index=len(self.rows))

    def unpack(self, rows):
        return {"time": rows[:, 0], "x": rows[:, 1]}

    def ring_signals(self):
        return {"time": None, "x": None}


def test_the_archives_of_the_boxes_keep_the_same_ticks_at_the_same_times_whatever_their_passes(station):
    kept = {}
    for box, first_tick, read_from in (("A", 0, 3), ("B", 5, 11)):
        ring = _Ring(first_tick, 60, seed=len(kept))
        archive = SampleArchive(SimpleNamespace(reader=lambda ring=ring: ring, latest={"period_s": 1e-3}),
                                None, 100.0, box_id=box)
        archive._index = read_from                               # its pass began there
        names, rows = archive._take()
        assert names == ["time", "x"]
        kept[box] = rows[:, 0]
        np.testing.assert_array_equal(rows[:, 1], np.cos(ring.rows[np.rint(rows[:, 0] * 1e3).astype(int)
                                                                   - first_tick, 0]))   # the tick's own values
    # ticks 10·k (100 Hz), each at its tick's time
    assert kept["A"].tolist() == [k * 1e-3 for k in (10, 20, 30, 40, 50)]
    assert kept["B"].tolist() == [k * 1e-3 for k in (20, 30, 40, 50, 60)]


def test_the_archives_of_a_station_keep_the_same_ticks_and_tag_their_box(station):
    session, run = station
    time = np.arange(3, 40) * 1e-3                              # a pass that began at tick 3
    assert np.flatnonzero(on_stride(time, 1e-3, 10)).tolist() == [7, 17, 27]    # ticks 10, 20, 30
    assert on_stride(time + 1e-7, 1e-3, 10).tolist() == on_stride(time, 1e-3, 10).tolist()
    store_chunk(lambda: _Borrowed(session), ["time", "x"], np.array([[0.01, 1.0], [0.02, 2.0]]), box="C")
    assert samples.sampled_boxes(session, run.id) == ["C"]
    assert samples.query(session, run.id, 0, 1).columns == ["time", "C.x"]
    with pytest.raises(ValueError, match="box 'D'"):
        SampleArchive(None, None, 100.0, box_id="D")
    assert SampleArchive(None, None, 100.0, box_id="B").box_id == "B"


# ---- the API ---------------------------------------------------------------------------------------
class _Archive:
    def __init__(self):
        self.flushed = 0

    def flush(self):
        self.flushed += 1
        return 0


def test_a_run_starting_or_stopping_flushes_every_boxs_archive():
    from backend.api.routes.runs import _flush_archive

    archives = {"A": _Archive(), "B": _Archive(), "C": None}       # C: a box whose archive is not up yet
    boxes = {box: SimpleNamespace(archive=archive) for box, archive in archives.items()}
    request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(station=SimpleNamespace(boxes=boxes),
                                                                        archive=archives["A"])))
    _flush_archive(request)
    assert (archives["A"].flushed, archives["B"].flushed) == (1, 1)
    one_box = _Archive()
    _flush_archive(SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(archive=one_box))))
    assert one_box.flushed == 1


def test_the_runs_api_filters_by_box_and_exports_every_box(tmp_path):
    with app_without_worker(tmp_path / "data") as client:
        response = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
        client.cookies.clear()
        admin = {"Authorization": f"Bearer {response.json()['token']}"}
        assert client.post("/api/control/claim", headers=admin).status_code == 200
        run = client.post("/api/runs", headers=admin, json={"specimen_name": "frame"}).json()
        with client.app.state.sessionmaker() as session:
            opened = runs.get_run(session, run["id"])
            _two_box_run(session, opened)
            for box in ("A", "B"):
                _append(session, opened, box, np.arange(0, 100), ["time", "stroke.X1"], 30)
        base = f"/api/runs/{run['id']}"

        page = client.get(f"{base}/steps", headers=admin).json()
        assert page["boxes"] == ["A", "B"] and page["total"] == 5
        assert [(s["box"], s["step"], s["station_step"]) for s in page["items"]] == [
            ("A", 1, 1), ("B", 1, 1), ("A", 2, 2), ("B", 2, 2), ("A", 3, None)]
        of_b = client.get(f"{base}/steps", headers=admin, params={"box": "B"}).json()
        assert of_b["total"] == 2 and {s["box"] for s in of_b["items"]} == {"B"} and of_b["boxes"] == ["A", "B"]

        together = client.get(f"{base}/samples", headers=admin).json()
        assert together["columns"] == ["time", "A.stroke.X1", "B.stroke.X1"] and together["units"] == ["s", "m", "m"]
        assert len(together["rows"]) == 100
        alone = client.get(f"{base}/samples", headers=admin, params={"box": "A"}).json()
        assert alone["columns"] == ["time", "stroke.X1"]

        for path in ("steps", "samples", "samples.csv"):
            for bad in ("D", "a", "AB", ""):
                assert client.get(f"{base}/{path}", headers=admin, params={"box": bad}).status_code == 422

        exported = client.get(f"{base}/samples.csv", headers=admin)
        assert exported.status_code == 200 and exported.headers["content-type"].startswith("text/csv")
        table = list(csv.reader(io.StringIO(exported.text)))
        assert table[0] == ["time [s]", "A.stroke.X1 [m]", "B.stroke.X1 [m]"] and len(table) == 101
        of_a = client.get(f"{base}/samples.csv", headers=admin, params={"box": "A"})
        assert 'samples-0-1e+09-A.csv"' in of_a.headers["content-disposition"]
        assert of_a.text.startswith("time [s],stroke.X1 [m]\n")
        assert client.get(f"{base}/samples.csv", headers=admin, params={"t_from": 5, "t_to": 1}).status_code == 422

        steps_csv = list(csv.reader(io.StringIO(client.get(f"{base}/export.csv", headers=admin).text)))
        assert steps_csv[0][-2:] == ["Box", "Station Step"] and [r[-2] for r in steps_csv[1:]] == [
            "A", "B", "A", "B", "A"]
        document = client.get(f"{base}/export.json", headers=admin).json()
        assert document["run"]["boxes"] == ["A", "B"] and {s["box"] for s in document["steps"]} == {"A", "B"}


# ---- a two-box station served: its station step stored as both boxes' records --------------------
def _box_command(api, box: str, method: str, **params):
    response = api.post(f"/api/boxes/{box}/commands/{method}", json=params)
    assert response.status_code == 200, f"{box} {method}: {response.status_code} {response.text}"
    return response.json().get("result")


def _box_ready(api, box: str) -> None:
    """Box ``box`` balanced, at high pressure and idle (its safe start)."""
    idle = lambda status: status["phase"] == "idle" and status["balanced"]       # noqa: E731
    if not _box_command(api, box, "status")["balanced"]:
        _box_command(api, box, "auto_balance")
    wait_until(lambda: idle(_box_command(api, box, "status")), 60.0, message=f"box {box} balanced")
    for pressure in ("low", "high"):
        _box_command(api, box, "pressure", state=pressure)


def test_a_served_station_steps_records_are_stored_as_both_boxes_with_their_station_step(tmp_path):
    data_dir = tmp_path / "data"
    install_station(Settings(data_dir=data_dir), StationConfig.model_validate(
        {"name": "two piers", "boxes": [{"id": "A"}, {"id": "B", "placement": {"position_m": [1.5, 0, 0]}}]}))
    with running_app(data_dir, live=True) as api:
        wait_until(lambda: api.get("/api/health").json()["boxes"].get("B", {}).get("connected"), 60.0,
                   message="box B's worker")
        assert api.post("/api/control/claim").status_code == 200
        for box in ("A", "B"):
            _box_ready(api, box)
        run = api.post("/api/runs", json={"specimen_name": "two piers"}).json()
        targets = {"A": [0.001, 0, 0, 0, 0, 0], "B": [0, -0.001, 0, 0, 0, 0]}
        response = api.post("/api/station/step", json={"targets": targets,
                                                      "settings": {"ramp_time_s": 0.3, "hold_time_s": 0.2}})
        assert response.status_code == 200, response.text
        page = wait_until(lambda: (lambda p: p if p["total"] == 2 else None)(
            api.get(f"/api/runs/{run['id']}/steps").json()), 30.0, message="both boxes' records")
        assert page["boxes"] == ["A", "B"] and sorted(s["box"] for s in page["items"]) == ["A", "B"]
        assert len({s["station_step"] for s in page["items"]}) == 1 and page["items"][0]["station_step"] >= 1
        for s in page["items"]:
            assert s["target"][:2] == pytest.approx(targets[s["box"]][:2], abs=1e-9)
        assert api.post("/api/runs/stop", json={"exit_status": "success"}).status_code == 200   # flushes both
        together = api.get(f"/api/runs/{run['id']}/samples", params={"max_points": 100}).json()
        assert {"A.measured_displacement.x", "B.measured_displacement.y"} <= set(together["columns"])
        exported = list(csv.DictReader(io.StringIO(api.get(f"/api/runs/{run['id']}/export.csv").text)))
        assert sorted(r["Box"] for r in exported) == ["A", "B"] and len({r["Station Step"] for r in exported}) == 1
        api.post("/api/control/release")
