"""Configurations saved before the ``hardware`` section (the simulated box at
the top level as ``box``) still load: from the database and from worker-config.json."""

from __future__ import annotations

import json

from backend.services import configurations, users, worker_settings
from storage_fixtures import ADMIN_PASSWORD, migrated, open_session

OLD = {"box": {"preset": "fifth-scale-right", "specimen": {"kind": "linear-beam-column", "params": {}}},
       "ramp_hold": {"ramp_time_s": 1.5}, "heartbeat_timeout_s": 2.0}


def test_a_saved_configuration_of_the_old_shape_loads_as_simulated_hardware(tmp_path):
    session, engine = open_session(migrated(tmp_path / "om.db"))
    try:
        with session:
            admin = users.ensure_first_admin(session, ADMIN_PASSWORD) or users.get(session, "admin")
            configurations.save(session, "pier", OLD, user=admin)
            found = configurations.get(session, "pier")
            assert found.document == OLD                        # versions are never rewritten
            config = worker_settings.validate(found.document)
    finally:
        engine.dispose()
    assert config.hardware.kind == "simulated" and config.hardware.preset == "fifth-scale-right"
    assert config.hardware.specimen.kind == "linear-beam-column" and config.ramp_hold.ramp_time_s == 1.5


def test_an_old_worker_config_file_loads_and_is_written_back_in_the_new_shape(tmp_path):
    path = tmp_path / "worker-config.json"
    path.write_text(json.dumps(OLD))
    config = worker_settings.read_or_create(path)
    assert config.hardware.preset == "fifth-scale-right"
    new = json.loads(config.model_dump_json())
    assert "box" not in new and new["hardware"]["kind"] == "simulated"
    assert worker_settings.validate(new) == config
