"""A stiffness measurement journaled by the worker is stored with the run (DESIGN §6)."""

from __future__ import annotations

import numpy as np

from backend.services import runs, steps, users
from control_worker.control.stiffness_probe import RECORD_KIND, StiffnessMeasurement
from storage_fixtures import OPERATOR_PASSWORD, migrated, open_session


def _record() -> dict:
    """A measurement's record as ``Worker._record`` journals it."""
    k = np.diag([7.5e6, 7.5e6, 2.3e7, 2.3e5, 2.3e5, 4.9e4])
    six = np.ones(6)
    measurement = StiffnessMeasurement(
        stiffness=k, fitted=k, condition_number=13.9, amplitudes=six * 1e-4, load_change=six * 500,
        load_noise=six * 2, displacement=six * 5e-5, displacement_noise=six * 1e-6, residual=six,
        start_pose=np.zeros(6), start_loads=np.zeros(6), measured=six * 1e-7, loads=six * 3, step=25,
        increments=[{"dof": "x", "du": [1e-4] + [0.0] * 5, "df": [750.0] + [0.0] * 5}])
    record = measurement.to_dict()
    record.update(kinematic_jacobian=np.eye(6).tolist(), time=51.2, timing={"late_ticks": 0})
    return record


def test_a_stiffness_probe_record_is_stored_with_the_run(tmp_path):
    session, engine = open_session(migrated(tmp_path / "db.sqlite3"))
    try:
        operator = users.create_user(session, "operator1", OPERATOR_PASSWORD, role="operator")
        run = runs.start_run(session, operator, {})
        record = _record()
        assert steps.store_journal_entry(session, run.id, {"seq": 1, "record": record})
        stored = steps.list_steps(session, run.id).items[0]
        assert (stored.kind, stored.step, stored.worker_step, stored.converged) == (RECORD_KIND, 1, 25, True)
        assert stored.command == stored.target == [0.0] * 6          # the pose it probed about
        assert stored.record["stiffness"] == record["stiffness"] and stored.record["warnings"] == []
        assert len(steps.export_csv(session, run.id).splitlines()) == 2           # the header and its row
    finally:
        session.close()
        engine.dispose()
