"""``lbcb-om export``: every format to the default or a given file, the JSON summary, the
progress over the chunks, and the refusals (unknown run, existing file, a folder it cannot
write, a database not at this version's schema), none leaving a file behind; Ctrl-C exits
130 with nothing written; the database is never written."""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from backend.cli import export_cmd, main
from backend.db.session import downgrade
from backend.services import runs, samples, steps, users

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "backend"))
from storage_fixtures import journal_entry, migrated, open_session  # noqa: E402

CHUNKS = 5
COLUMNS = ["time", "stroke.X1", "force.X1"]


@pytest.fixture
def data_dir(tmp_path):
    """A data folder whose SQLite database holds run 1: two steps and five chunks of samples."""
    folder = tmp_path / "data"
    folder.mkdir()
    session, engine = open_session(migrated(folder / "lbcb-om.sqlite3"))
    with session:
        users.ensure_first_admin(session, "export-admin-password")
        run = runs.start_run(session, users.get_by_username(session, "admin"), {}, specimen_name="cli")
        for seq in (1, 2):
            steps.store_journal_entry(session, run.id, journal_entry(seq))
        for k in range(CHUNKS):
            time = k + np.arange(10) / 10
            samples.append_chunk(session, run.id, float(time[0]), float(time[-1]), COLUMNS,
                                 np.c_[time, 1e-3 * time, 1e3 * time])
    engine.dispose()
    return folder


def _export(data_dir: Path, *args: str) -> int:
    return main(["export", *args, "--data-dir", str(data_dir)])


def _database_digest(data_dir: Path) -> str:
    return hashlib.sha256((data_dir / "lbcb-om.sqlite3").read_bytes()).hexdigest()


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_run_exports_to_the_working_directory_and_says_what_it_wrote(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = _database_digest(data_dir)
    assert _export(data_dir, "1", "--format", "mat", "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["path"] == str(tmp_path / "run-1.mat") and summary["bytes"] == (tmp_path / "run-1.mat").stat().st_size
    assert (summary["steps"], summary["samples"]) == (2, CHUNKS * 10) and summary["seconds"] >= 0
    mat = scipy.io.loadmat(tmp_path / "run-1.mat", simplify_cells=True)
    assert mat["run"]["specimen_name"] == "cli" and mat["samples"]["force_X1"].shape == (CHUNKS * 10,)
    assert _export(data_dir, "1", "--format", "h5") == 0
    assert capsys.readouterr().out.startswith(f"{tmp_path / 'run-1.h5'}: ")
    assert _database_digest(data_dir) == before                       # read only
    assert _files(tmp_path) == ["data", "run-1.h5", "run-1.mat"]


def test_csv_and_json_are_the_archive_pages_downloads(data_dir, tmp_path):
    session, engine = open_session(f"sqlite:///{data_dir / 'lbcb-om.sqlite3'}")
    with session:
        expected = {"csv": steps.export_csv(session, 1), "json": steps.export_json(session, 1)}
    engine.dispose()
    for fmt, text in expected.items():
        assert _export(data_dir, "1", "--format", fmt, "--out", str(tmp_path / f"steps.{fmt}")) == 0
        assert (tmp_path / f"steps.{fmt}").read_text() == text


def test_progress_counts_the_chunks_read(data_dir, tmp_path, monkeypatch):
    shown = {}

    class Bar:
        def advance(self, amount: float = 1.0) -> None:
            shown["advanced"] = shown.get("advanced", 0) + amount

    @contextlib.contextmanager
    def bar(description, total=None, *, quiet=False, stream=None):
        shown.update(description=description, total=total, quiet=quiet)
        yield Bar()

    monkeypatch.setattr(export_cmd, "progress_bar", bar)
    assert _export(data_dir, "1", "--format", "h5", "--out", str(tmp_path / "r.h5")) == 0
    assert shown == {"description": "export r.h5", "total": CHUNKS, "quiet": False, "advanced": CHUNKS}
    assert _export(data_dir, "1", "--format", "mat", "--out", str(tmp_path / "r.mat"), "--json") == 0
    assert shown["quiet"] is True


def test_refusals_exit_2_and_leave_nothing(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert _export(data_dir, "7", "--format", "mat") == 2
    assert "no run 7" in capsys.readouterr().err.lower()
    assert _export(data_dir, "7", "--format", "h5", "--hybrid") == 2
    assert "no hybrid run 7" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:
        _export(data_dir, "1", "--format", "xlsx")
    assert exited.value.code == 2
    (tmp_path / "run-1.mat").write_text("kept")
    assert _export(data_dir, "1", "--format", "mat") == 2
    assert "exists" in capsys.readouterr().err and (tmp_path / "run-1.mat").read_text() == "kept"
    assert _export(data_dir, "1", "--format", "mat", "--force") == 0
    assert scipy.io.loadmat(tmp_path / "run-1.mat", simplify_cells=True)["run"]["id"] == 1
    assert _export(data_dir, "1", "--format", "h5", "--out", "/proc/run-1.h5") == 2     # nobody writes there
    assert "cannot write /proc/run-1.h5" in capsys.readouterr().err
    assert _export(data_dir, "1", "--format", "mat", "--out", str(tmp_path / "none" / "r.mat")) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert _export(tmp_path / "empty", "1", "--format", "mat") == 2
    assert "there is no database" in capsys.readouterr().err
    assert _files(tmp_path) == ["data", "run-1.mat"]


def test_a_database_not_at_this_versions_schema_is_refused_unchanged(data_dir, tmp_path, capsys):
    url = f"sqlite:///{data_dir / 'lbcb-om.sqlite3'}"
    downgrade(url, "-1")
    before = _database_digest(data_dir)
    assert _export(data_dir, "1", "--format", "mat", "--out", str(tmp_path / "r.mat")) == 2
    assert "lbcb-om db upgrade" in capsys.readouterr().err
    assert _database_digest(data_dir) == before and not (tmp_path / "r.mat").exists()


@pytest.mark.parametrize("fmt", ["mat", "h5"])
def test_ctrl_c_exits_130_and_removes_the_partial_file(data_dir, tmp_path, monkeypatch, capsys, fmt):
    class Interrupting:
        def advance(self, amount: float = 1.0) -> None:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def bar(description, total=None, *, quiet=False, stream=None):
        yield Interrupting()

    monkeypatch.setattr(export_cmd, "progress_bar", bar)
    out = tmp_path / "out"
    out.mkdir()
    assert _export(data_dir, "1", "--format", fmt, "--out", str(out / f"r.{fmt}")) == 130
    assert "interrupted" in capsys.readouterr().err
    assert _files(out) == []                       # no file, no partial, no spool folder
