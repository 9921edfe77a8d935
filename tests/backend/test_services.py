"""The storage services, their results and their refusals (backend/services/)."""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import select

from backend.core.security import hash_token, verify_password
from backend.db.models import Event, LoginSession, utcnow
from backend.services import audit, auth, configurations, control, runs, samples, steps, users
from database_choice import copy_of
from storage_fixtures import (ADMIN_PASSWORD, OPERATOR_PASSWORD, VIEWER_PASSWORD, journal_entry, migrated,
                              open_session)


@pytest.fixture(scope="module")
def templates(tmp_path_factory):
    """Two migrated files, one empty and one with an admin, two operators and a viewer (scrypt is slow)."""
    folder = tmp_path_factory.mktemp("templates")
    empty = migrated(folder / "empty.sqlite3")
    staffed = copy_of(empty, folder / "staffed.sqlite3")
    session, engine = open_session(staffed)
    with session:
        users.ensure_first_admin(session, ADMIN_PASSWORD)
        users.create_user(session, "operator1", OPERATOR_PASSWORD, role="operator")
        users.create_user(session, "operator2", OPERATOR_PASSWORD, role="operator")
        users.create_user(session, "viewer1", VIEWER_PASSWORD, role="viewer")
    engine.dispose()  # the last connection checkpoints the WAL into the file
    return {"empty": empty, "staffed": staffed}


def _session_on(template, path):
    session, engine = open_session(copy_of(template, path))
    yield session
    session.close()
    engine.dispose()


@pytest.fixture
def session(templates, tmp_path):
    yield from _session_on(templates["staffed"], tmp_path / "db.sqlite3")


@pytest.fixture
def empty_session(templates, tmp_path):
    yield from _session_on(templates["empty"], tmp_path / "empty.sqlite3")


@pytest.fixture
def people(session):
    names = ("admin", "operator1", "operator2", "viewer1")
    return {name: users.get_by_username(session, name) for name in names}


def kinds(session) -> list[str]:
    return list(session.scalars(select(Event.kind).order_by(Event.id)))


# ---- users ------------------------------------------------------------------------------
@pytest.mark.parametrize("username", ["ab", "a" * 33, "Operator", "op erator", "op@lab", ""])
def test_bad_usernames_are_refused(session, username):
    with pytest.raises(users.InvalidUser, match="username"):
        users.create_user(session, username, "long enough password")


def test_passwords_need_ten_characters_and_roles_must_exist(session):
    with pytest.raises(users.InvalidUser, match="password"):
        users.create_user(session, "newuser", "123456789")
    with pytest.raises(users.InvalidUser, match="role"):
        users.create_user(session, "newuser", "1234567890", role="root")
    user = users.create_user(session, "a.b_c-9", "1234567890", role="operator")
    assert (user.role, user.disabled) == ("operator", False)
    assert verify_password("1234567890", user.password_hash) and "1234567890" not in user.password_hash
    assert users.create_user(session, "x" * 32, "1234567890").role == "viewer"
    assert kinds(session)[-2:] == ["user-create", "user-create"]


def test_duplicate_usernames_are_refused(session):
    with pytest.raises(users.UsernameTaken):
        users.create_user(session, "operator1", "another password")
    assert [u.username for u in users.list_users(session)] == ["admin", "operator1", "operator2", "viewer1"]


def test_first_admin_gets_a_random_password_once(empty_session):
    password = users.ensure_first_admin(empty_session, None)
    assert isinstance(password, str) and len(password) == 20
    assert auth.login(empty_session, "admin", password).user.role == "admin"
    assert users.ensure_first_admin(empty_session, None) is None
    assert len(users.list_users(empty_session)) == 1


def test_first_admin_takes_the_environment_password(empty_session):
    with pytest.raises(users.InvalidUser):
        users.ensure_first_admin(empty_session, "short")
    assert users.ensure_first_admin(empty_session, ADMIN_PASSWORD) is None
    assert auth.login(empty_session, "admin", ADMIN_PASSWORD).user.username == "admin"


def test_the_last_admin_stays(session, people):
    admin = people["admin"]
    with pytest.raises(users.LastAdmin):
        users.update_user(session, admin, role="operator")
    with pytest.raises(users.LastAdmin):
        users.update_user(session, admin, disabled=True)
    users.update_user(session, people["operator1"], role="admin", changed_by=admin)
    users.update_user(session, admin, role="viewer", changed_by=people["operator1"])
    assert admin.role == "viewer" and kinds(session)[-1] == "user-change"


def test_a_refused_user_update_changes_nothing(session, people):
    """The bug: the password was changed before the role change was refused."""
    admin = people["admin"]
    token = auth.login(session, "admin", ADMIN_PASSWORD).token
    events = len(kinds(session))
    with pytest.raises(users.LastAdmin):
        users.update_user(session, admin, password="another admin password", role="viewer")
    session.rollback()
    assert auth.login(session, "admin", ADMIN_PASSWORD).user is admin
    assert auth.resolve(session, token) is admin and admin.role == "admin"
    with pytest.raises(users.InvalidUser):
        users.update_user(session, people["operator1"], role="viewer", password="short")
    assert people["operator1"].role == "operator"
    assert len(kinds(session)) == events + 1          # the one login above


def test_password_change_and_disabling_end_sessions(session, people):
    operator = people["operator1"]
    token = auth.login(session, "operator1", OPERATOR_PASSWORD).token
    users.update_user(session, operator, password="a new password")
    assert auth.resolve(session, token) is None
    with pytest.raises(auth.AuthenticationFailed):
        auth.login(session, "operator1", OPERATOR_PASSWORD)
    token = auth.login(session, "operator1", "a new password").token
    users.update_user(session, operator, disabled=True, changed_by=people["admin"])
    assert auth.resolve(session, token) is None
    with pytest.raises(auth.AuthenticationFailed):
        auth.login(session, "operator1", "a new password")
    users.update_user(session, operator, disabled=False)
    assert auth.login(session, "operator1", "a new password").user is operator


# ---- auth -------------------------------------------------------------------------------
def test_login_resolve_logout(session, people):
    issued = auth.login(session, "operator1", OPERATOR_PASSWORD)
    stored = session.scalars(select(LoginSession)).one()
    assert stored.token_hash == hash_token(issued.token) != issued.token
    assert issued.expires_at - stored.created_at == timedelta(hours=12)
    soon, later = stored.created_at + timedelta(seconds=30), stored.created_at + timedelta(hours=1)
    assert auth.resolve(session, issued.token, now=soon) is people["operator1"]
    assert stored.last_seen == stored.created_at  # written at most once a minute
    assert auth.resolve(session, issued.token, now=later) is people["operator1"]
    assert stored.last_seen == later
    assert auth.resolve(session, issued.token + "x") is None
    assert auth.logout(session, issued.token) is True
    assert auth.resolve(session, issued.token) is None
    assert auth.logout(session, issued.token) is False
    assert kinds(session)[-2:] == ["login", "logout"]


def test_wrong_password_and_unknown_user_fail_alike(session):
    with pytest.raises(auth.AuthenticationFailed) as wrong:
        auth.login(session, "operator1", "not the password")
    with pytest.raises(auth.AuthenticationFailed) as unknown:
        auth.login(session, "nobody", OPERATOR_PASSWORD)
    assert str(wrong.value) == str(unknown.value)
    assert isinstance(wrong.value, PermissionError)
    assert kinds(session)[-2:] == ["login-failed", "login-failed"]
    assert session.scalars(select(LoginSession)).all() == []


def test_sessions_expire(session):
    start = utcnow()
    issued = auth.login(session, "viewer1", VIEWER_PASSWORD, lifetime=timedelta(hours=1), now=start)
    assert auth.resolve(session, issued.token, now=start + timedelta(minutes=59)) is not None
    assert auth.resolve(session, issued.token, now=start + timedelta(hours=1)) is None
    auth.login(session, "viewer1", VIEWER_PASSWORD, now=start)
    assert auth.purge_expired(session, now=start + timedelta(hours=2)) == 1
    assert len(session.scalars(select(LoginSession)).all()) == 1


def test_role_checks(people):
    expected = {"viewer1": {"viewer"}, "operator1": {"viewer", "operator"},
                "admin": {"viewer", "operator", "admin"}}
    for name, allowed in expected.items():
        for role in ("viewer", "operator", "admin"):
            assert auth.has_role(people[name], role) == (role in allowed)
            if role in allowed:
                auth.require_role(people[name], role)
            else:
                with pytest.raises(auth.InsufficientRole):
                    auth.require_role(people[name], role)
    with pytest.raises(ValueError):
        auth.has_role(people["admin"], "root")
    people["admin"].disabled = True
    assert not auth.has_role(people["admin"], "viewer")


# ---- control ----------------------------------------------------------------------------
def test_claim_and_release(session, people):
    op1, op2 = people["operator1"], people["operator2"]
    auth.login(session, "operator1", OPERATOR_PASSWORD)
    with pytest.raises(auth.InsufficientRole):
        control.claim(session, people["viewer1"])
    assert control.holder(session) is None
    lease = control.claim(session, op1)
    assert control.claim(session, op1) is lease and control.holder(session) is op1
    control.require_control(session, op1)
    with pytest.raises(control.ControlHeld) as held:
        control.claim(session, op2)
    assert held.value.holder is op1
    with pytest.raises(control.NotInControl):
        control.require_control(session, op2)
    assert control.release(session, op2) is False and control.holder(session) is op1
    assert control.release(session, op1) is True and control.holder(session) is None
    assert control.release(session, op1) is False
    control.claim(session, op2)
    assert control.holder(session) is op2
    assert kinds(session)[-3:] == ["control-claim", "control-release", "control-claim"]


def test_a_holder_without_valid_sessions_loses_control(session, people):
    start = utcnow()
    auth.login(session, "operator1", OPERATOR_PASSWORD, lifetime=timedelta(hours=1), now=start)
    control.claim(session, people["operator1"], now=start)
    with pytest.raises(control.ControlHeld):
        control.claim(session, people["operator2"], now=start + timedelta(minutes=30))
    control.claim(session, people["operator2"], now=start + timedelta(hours=2))
    assert control.holder(session) is people["operator2"]
    event = session.scalars(select(Event).order_by(Event.id.desc())).first()
    assert (event.kind, event.data) == ("control-claim", {"previous": "operator1"})


def test_admins_may_take_over(session, people):
    auth.login(session, "operator1", OPERATOR_PASSWORD)
    auth.login(session, "operator2", OPERATOR_PASSWORD)
    control.claim(session, people["operator1"])
    with pytest.raises(auth.InsufficientRole):
        control.claim(session, people["operator2"], force=True)
    with pytest.raises(control.ControlHeld):
        control.claim(session, people["admin"])
    with pytest.raises(ValueError, match="needs a reason"):
        control.claim(session, people["admin"], force=True, reason="  ")
    assert control.holder(session) is people["operator1"]
    control.claim(session, people["admin"], force=True, reason="the specimen needs a check")
    assert control.holder(session) is people["admin"]
    event = session.scalars(select(Event).order_by(Event.id.desc())).first()
    assert (event.kind, event.user_id, event.data) == ("control-takeover", people["admin"].id,
                                                        {"previous": "operator1",
                                                         "reason": "the specimen needs a check"})


# ---- audit ------------------------------------------------------------------------------
def test_audit_record_and_list(session, people):
    run = runs.start_run(session, people["operator1"], {"box": "uiuc"})
    event = audit.record(session, "limit-trip", "X1 stroke", user=people["operator1"], run=run,
                         data={"channel": "X1", "value": 0.051})
    assert event.time.tzinfo is not None and event.data["value"] == 0.051
    assert audit.list_events(session, kind="limit-trip") == [event]
    assert [e.kind for e in audit.list_events(session, run_id=run.id)] == ["limit-trip", "run-start"]
    assert audit.list_events(session, since=event.time)[0] is event
    assert len(audit.list_events(session, limit=1)) == 1
    for kind in ("", "k" * 33):
        with pytest.raises(ValueError):
            audit.record(session, kind, "bad")
    with pytest.raises(ValueError):
        audit.list_events(session, limit=0)


# ---- configurations ---------------------------------------------------------------------
def test_configuration_versions(session, people):
    first = configurations.save(session, "pier", {"gain": 1}, user=people["operator1"], comment="first")
    second = configurations.save(session, "pier", {"gain": 2})
    other = configurations.save(session, "column", {"gain": 9})
    assert (first.version, second.version, other.version) == (1, 2, 1)
    assert configurations.get(session, "pier") is second
    assert configurations.get(session, "pier", 1).document == {"gain": 1}
    assert [c.version for c in configurations.versions(session, "pier")] == [1, 2]
    assert [(c.name, c.version) for c in configurations.list_latest(session)] == [("column", 1), ("pier", 2)]
    assert configurations.versions(session, "nothing") == []
    with pytest.raises(configurations.ConfigurationNotFound):
        configurations.get(session, "pier", 3)
    with pytest.raises(configurations.ConfigurationNotFound):
        configurations.get(session, "nothing")
    for name, document in ((" pier", {}), ("", {}), ("x" * 101, {}), ("tab\tname", {}), ("pier", [1])):
        with pytest.raises(configurations.InvalidConfiguration):
            configurations.save(session, name, document)
    assert kinds(session).count("configuration-save") == 3


def test_configuration_export_import_round_trip(session, empty_session):
    document = {"box": "uiuc", "limits": {"stroke_m": [-0.05, 0.05]}, "gains": [0.5] * 6}
    configurations.save(session, "pier", {"old": True})
    saved = configurations.save(session, "pier", document, comment="tuned gains")
    exported = configurations.export_document(saved)
    assert exported["version"] == 2
    imported = configurations.import_document(empty_session, json.dumps(exported))
    assert configurations.export_document(imported) | {"created_at": None, "version": None} == \
        exported | {"created_at": None, "version": None}
    assert imported.version == 1
    again = configurations.import_document(session, exported)
    assert (again.version, again.document, again.comment) == (3, document, "tuned gains")
    for bad in ("not json", "[1]", {"document": {}}, {"name": "x"},
                {"name": "x", "document": {}, "comment": 1}):
        with pytest.raises(configurations.InvalidConfiguration):
            configurations.import_document(session, bad)


# ---- runs -------------------------------------------------------------------------------
def test_run_start_stop(session, people):
    operator = people["operator1"]
    with pytest.raises(auth.InsufficientRole):
        runs.start_run(session, people["viewer1"], {})
    run = runs.start_run(session, operator, {"box": "uiuc"}, "notes", specimen_name="pier 1")
    assert runs.open_run(session) is run and run.exit_status is None and run.stopped_at is None
    with pytest.raises(runs.RunAlreadyOpen):
        runs.start_run(session, people["operator2"], {})
    with pytest.raises(ValueError):
        runs.stop_run(session, "fine")
    stopped = runs.stop_run(session, "aborted", "operator stop", user=operator)
    assert stopped is run and (run.exit_status, run.reason) == ("aborted", "operator stop")
    assert run.stopped_at >= run.started_at and runs.open_run(session) is None
    with pytest.raises(runs.NoOpenRun):
        runs.stop_run(session, "success")
    second = runs.start_run(session, operator, {"box": "uiuc"})
    assert [r.id for r in runs.list_runs(session)] == [second.id, run.id]
    assert runs.get_run(session, run.id) is run
    with pytest.raises(runs.RunNotFound):
        runs.get_run(session, 999)
    with pytest.raises(ValueError):
        runs.start_run(session, operator, [1, 2])


def test_open_runs_are_marked_interrupted(session, people):
    assert runs.interrupt_open_runs(session) == 0
    run = runs.start_run(session, people["operator1"], {})
    assert runs.interrupt_open_runs(session, reason="power cut") == 1
    assert (run.exit_status, run.reason) == ("interrupted", "power cut") and runs.open_run(session) is None
    assert kinds(session)[-1] == "run-interrupted"


# ---- steps ------------------------------------------------------------------------------
@pytest.fixture
def run(session, people):
    return runs.start_run(session, people["operator1"], {"box": "uiuc"})


def test_journal_storage_is_idempotent(session, run):
    entry = journal_entry(1)
    assert steps.store_journal_entry(session, run.id, entry) is True
    redelivered = {"seq": 1, "record": entry["record"], "redelivered": True}
    assert steps.store_journal_entry(session, run.id, redelivered) is False
    assert steps.count_steps(session, run.id) == 1
    stored = steps.list_steps(session, run.id).items[0]
    record = entry["record"]
    assert (stored.journal_seq, stored.step, stored.substep) == (1, 1, 0)
    assert stored.iteration == record["iterations"]
    assert (stored.kind, stored.time_s, stored.converged) == ("step", 10.0, True)
    assert stored.command == stored.target == record["target"]
    assert stored.measured_cartesian == record["measured"] and stored.loads == record["loads"]
    assert (stored.strokes, stored.forces, stored.commands) == (record["strokes"], record["forces"],
                                                               record["commands"])
    assert stored.jacobian == record["kinematic_jacobian"] and stored.record == record


def test_mixed_steps_keep_their_cartesian_command(session, run):
    entry = journal_entry(7, kind="mixed-step")
    assert steps.store_journal_entry(session, run.id, entry)
    stored = steps.list_steps(session, run.id).items[0]
    assert stored.command == entry["record"]["command"] != stored.target
    # The actuator side of a mixed step is its last ramp's.
    assert (stored.strokes, stored.forces, stored.commands, stored.converged) == (
        entry["record"]["strokes"], entry["record"]["forces"], entry["record"]["commands"], False)


def test_bad_journal_entries_are_refused(session, run):
    good = journal_entry(1)
    for bad in ({"record": good["record"]}, {"seq": 1}, {"seq": 0, "record": good["record"]},
                {"seq": 2, "record": {**good["record"], "kind": "function"}},
                {"seq": 3, "record": {k: v for k, v in good["record"].items() if k != "measured"}}):
        with pytest.raises(steps.InvalidJournalEntry):
            steps.store_journal_entry(session, run.id, bad)
    with pytest.raises(runs.RunNotFound):
        steps.store_journal_entry(session, 999, good)
    assert steps.count_steps(session, run.id) == 0


def test_steps_are_paged_in_journal_order(session, run):
    for seq in range(1, 26):
        steps.store_journal_entry(session, run.id, journal_entry(seq))
    page = steps.list_steps(session, run.id, offset=10, limit=10)
    assert page.total == 25 and [s.journal_seq for s in page.items] == list(range(11, 21))
    assert [s.journal_seq for s in steps.list_steps(session, run.id, offset=20, limit=10).items] == \
        list(range(21, 26))
    assert steps.list_steps(session, run.id, offset=30).items == []
    for offset, limit in ((-1, 10), (0, 0), (0, 1001)):
        with pytest.raises(ValueError):
            steps.list_steps(session, run.id, offset=offset, limit=limit)


EXPECTED_CSV_HEADER = (
    "Time [s],Step,Substep,Correction Step,Command Dx [m],Command Dy [m],Command Dz [m],Command Rx [rad],"
    "Command Ry [rad],Command Rz [rad],Dx [m],Dy [m],Dz [m],Rx [rad],Ry [rad],Rz [rad],Fx [N],Fy [N],Fz [N],"
    "Mx [N·m],My [N·m],Mz [N·m],Command X1 [m],Command X2 [m],Command Y1 [m],Command Z1 [m],Command Z2 [m],"
    "Command Z3 [m],LVDT X1 [m],LVDT X2 [m],LVDT Y1 [m],LVDT Z1 [m],LVDT Z2 [m],LVDT Z3 [m],Load Cell X1 [N],"
    "Load Cell X2 [N],Load Cell Y1 [N],Load Cell Z1 [N],Load Cell Z2 [N],Load Cell Z3 [N],Worker Step").split(",")


def test_csv_export(session, run):
    entries = [journal_entry(seq, kind="mixed-step" if seq == 4 else "step") for seq in range(1, 6)]
    for entry in entries:
        steps.store_journal_entry(session, run.id, entry)
    rows = list(csv.DictReader(io.StringIO(steps.export_csv(session, run.id))))
    assert list(rows[0]) == EXPECTED_CSV_HEADER
    rows = [{name.split(" [")[0]: value for name, value in row.items()} for row in rows]    # units off
    assert len(rows) == steps.count_steps(session, run.id) == 5
    record, row = entries[1]["record"], rows[1]
    assert float(row["Time"]) == record["time"] and int(row["Step"]) == 2 and row["Substep"] == "0"
    assert int(row["Correction Step"]) == record["iterations"]
    for i, (dof, load, actuator) in enumerate(zip(("Dx", "Dy", "Dz", "Rx", "Ry", "Rz"),
                                                  ("Fx", "Fy", "Fz", "Mx", "My", "Mz"),
                                                  ("X1", "X2", "Y1", "Z1", "Z2", "Z3"), strict=True)):
        assert float(row[f"Command {dof}"]) == record["target"][i]
        assert float(row[dof]) == record["measured"][i] and float(row[load]) == record["loads"][i]
        assert float(row[f"Command {actuator}"]) == record["commands"][i]
        assert float(row[f"LVDT {actuator}"]) == record["strokes"][i]
        assert float(row[f"Load Cell {actuator}"]) == record["forces"][i]
    mixed = rows[3]
    assert float(mixed["Command Dz"]) == entries[3]["record"]["command"][2]
    assert float(mixed["LVDT X1"]) == entries[3]["record"]["strokes"][0]
    assert float(mixed["Load Cell Z3"]) == entries[3]["record"]["forces"][5]
    with pytest.raises(runs.RunNotFound):
        steps.export_csv(session, 999)


def test_json_export_is_strict(session, run):
    entry = journal_entry(1)
    entry["record"]["convergence_time_s"] = math.nan
    steps.store_journal_entry(session, run.id, entry)
    steps.store_journal_entry(session, run.id, journal_entry(2, kind="mixed-step"))
    document = json.loads(steps.export_json(session, run.id), parse_constant=pytest.fail)
    assert document["run"]["id"] == run.id and document["run"]["operator"] == "operator1"
    assert document["run"]["configuration"] == {"box": "uiuc"} and document["run"]["stopped_at"] is None
    assert [s["seq"] for s in document["steps"]] == [1, 2]
    assert document["steps"][0]["record"]["convergence_time_s"] is None
    assert document["steps"][1]["record"] == journal_entry(2, kind="mixed-step")["record"]


# ---- samples ----------------------------------------------------------------------------
COLUMNS = ["time", "stroke_x1_m", "force_x1_n"]


def archive(session, run_id, chunks=10, rows=1000, t0=1.0e5, rate_hz=1000.0, **kwargs) -> np.ndarray:
    """``chunks`` one-second chunks of a sine with spikes; returns every row stored."""
    time = t0 + np.arange(chunks * rows) / rate_hz
    stroke = 0.01 * np.sin(2 * np.pi * 0.5 * (time - t0))
    force = 1e3 * np.cos(2 * np.pi * 0.5 * (time - t0))
    spikes = [len(time) * 1234 // 10000, len(time) * 5678 // 10000]
    stroke[spikes] = [0.04, -0.03]  # single-sample spikes decimation must keep
    data = np.c_[time, stroke, force]
    for block in np.split(data, chunks):
        samples.append_chunk(session, run_id, block[0, 0], block[-1, 0] + 0.5 / rate_hz, COLUMNS, block,
                             **kwargs)
    return data


def test_chunks_round_trip(session, run):
    exact = archive(session, run.id, chunks=2, rows=100, dtype="float64", compress=False)
    window = samples.query(session, run.id, -math.inf, math.inf)
    assert window.columns == COLUMNS and window.decimation == "none"
    np.testing.assert_array_equal(window.rows, exact)
    runs.stop_run(session, "success")
    second = runs.start_run(session, users.get_by_username(session, "operator1"), {})
    packed = archive(session, second.id, chunks=2, rows=100)
    rows = samples.query(session, second.id, -math.inf, math.inf).rows
    # float32: time offsets within a 0.1 s chunk to < 1e-8 s at t = 1e5 s; values to 2^-24 relative.
    np.testing.assert_allclose(rows[:, 0], packed[:, 0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(rows[:, 1:], packed[:, 1:], rtol=2**-23, atol=0)


def test_minmax_decimation_keeps_the_envelope(session, run):
    data = archive(session, run.id)
    t_from, t_to = data[500, 0], data[8600, 0]
    raw = data[(data[:, 0] >= t_from) & (data[:, 0] <= t_to)]
    for max_points in (2, 101, 400):
        window = samples.query(session, run.id, t_from, t_to, max_points=max_points)
        assert window.decimation == "minmax" and 0 < len(window.rows) <= max_points
        assert np.all((window.rows[:, 0] >= t_from) & (window.rows[:, 0] <= t_to))
        assert np.all(np.diff(window.rows[:, 0]) >= 0)
        np.testing.assert_allclose(window.rows[:, 1:].min(axis=0), raw[:, 1:].min(axis=0), rtol=1e-6)
        np.testing.assert_allclose(window.rows[:, 1:].max(axis=0), raw[:, 1:].max(axis=0), rtol=1e-6)
    assert window.rows[:, 1].max() == pytest.approx(0.04, rel=1e-6)  # the spike is there


def test_stride_decimation_returns_real_rows(session, run):
    data = archive(session, run.id, dtype="float64")
    window = samples.query(session, run.id, data[0, 0], data[-1, 0], max_points=333, method="stride")
    assert window.decimation == "stride" and 300 <= len(window.rows) <= 333
    assert np.all(np.isin(window.rows[:, 0], data[:, 0]))
    index = np.searchsorted(data[:, 0], window.rows[:, 0])
    np.testing.assert_array_equal(window.rows, data[index])
    assert np.all(np.diff(index) == np.diff(index)[0])  # evenly spaced


def test_small_windows_are_not_decimated(session, run):
    data = archive(session, run.id, dtype="float64")
    t_from, t_to = data[990, 0], data[1010, 0]  # spans two chunks
    window = samples.query(session, run.id, t_from, t_to, max_points=100)
    assert window.decimation == "none"
    np.testing.assert_array_equal(window.rows, data[990:1011])
    empty = samples.query(session, run.id, 0.0, 1.0)
    assert empty.columns == COLUMNS and empty.rows.shape == (0, 3)


def test_minmax_ignores_nans(session, run):
    time = np.arange(100) * 0.01
    values = np.where(np.arange(100) % 2 == 0, np.nan, np.arange(100.0))
    samples.append_chunk(session, run.id, 0.0, 1.0, ["time", "v"], np.c_[time, values], dtype="float64")
    rows = samples.query(session, run.id, 0.0, 1.0, max_points=10).rows
    assert len(rows) == 10 and not np.any(np.isnan(rows))
    assert (rows[:, 1].min(), rows[:, 1].max()) == (1.0, 99.0)


def test_bad_chunks_and_queries_are_refused(session, run):
    good = np.c_[np.arange(5) * 0.1, np.zeros(5)]
    bad_chunks = [
        (0.0, 1.0, ["x", "time"], good), (0.0, 1.0, ["time", "time"], good),
        (0.0, 1.0, ["time", "x", "y"], good), (0.0, 1.0, ["time", "x"], good[:0]),
        (0.1, 1.0, ["time", "x"], good), (0.0, 0.3, ["time", "x"], good),
        (0.0, 1.0, ["time", "x"], good[::-1]), (1.0, 0.0, ["time", "x"], good),
    ]
    for t0, t1, columns, rows in bad_chunks:
        with pytest.raises(ValueError):
            samples.append_chunk(session, run.id, t0, t1, columns, rows)
    with pytest.raises(ValueError):
        samples.append_chunk(session, run.id, 0.0, 1.0, ["time", "x"], good, dtype="float16")
    samples.append_chunk(session, run.id, 0.0, 1.0, ["time", "x"], good)
    with pytest.raises(ValueError, match="columns"):
        samples.append_chunk(session, run.id, 1.0, 2.0, ["time", "y"], good + [1.0, 0.0])
    with pytest.raises(runs.RunNotFound):
        samples.append_chunk(session, 999, 0.0, 1.0, ["time", "x"], good)
    for kwargs in ({"max_points": 1}, {"method": "lttb"}, {"t_from": 2.0, "t_to": 1.0}):
        with pytest.raises(ValueError):
            samples.query(session, run.id, **({"t_from": 0.0, "t_to": 1.0} | kwargs))
