"""The ``hardware`` section, chosen once, and the one factory that builds the ``Daq``.

Old configurations (the simulated box at the top level as ``box``) are read as
simulated hardware; a ``driver`` section validates what a lab would fill in and
building it refuses clearly while no driver is installed.
"""

from __future__ import annotations

import json
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from pydantic import ValidationError

from control_worker.__main__ import main as worker_main
from control_worker.hardware import factory
from control_worker.hardware.config import DriverHardware, SimulatedHardware
from control_worker.hardware.daq import Daq, Pressure
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.worker.config import WorkerConfig

OLD_BOX = {"preset": "fifth-scale-right", "seed": 3, "initial_length_errors_m": [0.001, 0, 0, 0, 0, -0.001],
           "specimen": {"kind": "linear-beam-column", "params": {}, "attached": True}}

DRIVER = {"kind": "driver", "preset": "fifth-scale-left", "driver": "acme-pxi", "options": {"device": "PXI1Slot2"},
          "channels": {"strokes": [f"ai{k}" for k in range(6)], "forces": [f"ai{k}" for k in range(8, 14)],
                       "commands": [f"ao{k}" for k in range(6)],
                       "pressure_low": "do0", "pressure_high": "do1", "emergency_stop": "do2"},
          "units": {"stroke_m_per_unit": [0.0076] * 6, "force_n_per_unit": [890.0] * 6,
                    "command_m_per_unit": [0.0076] * 6}}


def test_old_shape_is_read_as_simulated_hardware():
    old = WorkerConfig.model_validate({"box": OLD_BOX, "heartbeat_timeout_s": 0})
    new = WorkerConfig.model_validate({"hardware": {"kind": "simulated", **OLD_BOX}, "heartbeat_timeout_s": 0})
    assert old == new
    assert old.hardware.kind == "simulated" and old.hardware.preset == "fifth-scale-right"
    assert old.hardware.specimen.kind == "linear-beam-column" and old.hardware.seed == 3
    assert old.geometry().name == "fifth-scale-right"
    dumped = old.model_dump(mode="json")
    assert "box" not in dumped and dumped["hardware"]["kind"] == "simulated"
    assert WorkerConfig.model_validate(dumped) == old            # written back in the new shape, read the same


def test_old_shape_keyword_and_file(tmp_path):
    box = SimulatedBoxConfig(specimen=SpecimenModel(kind="none"))
    assert WorkerConfig(box=box).hardware.specimen.kind == "none"
    path = tmp_path / "worker-config.json"
    path.write_text(json.dumps({"box": OLD_BOX, "control_point_m": [0.0, 0.0, 0.1]}))
    loaded = WorkerConfig.load(path)
    assert loaded.hardware.preset == "fifth-scale-right" and loaded.control_point_m == (0.0, 0.0, 0.1)


def test_old_shape_errors_name_their_field():
    with pytest.raises(ValidationError, match="not both"):
        WorkerConfig.model_validate({"box": OLD_BOX, "hardware": {"kind": "simulated"}})
    with pytest.raises(ValidationError, match="must be an object"):
        WorkerConfig.model_validate({"box": "uiuc"})
    with pytest.raises(ValidationError, match="hardware"):      # an unknown box key still refused, under hardware
        WorkerConfig.model_validate({"box": {**OLD_BOX, "gains": 1.0}})


def test_limits_are_checked_against_the_hardware_preset():
    from control_worker.limit_settings import LimitSettings
    full_scale = LimitSettings.for_preset("full-scale-left").model_dump(mode="json")
    with pytest.raises(ValidationError, match="limits"):
        WorkerConfig.model_validate({"box": {"preset": "fifth-scale-left"}, "limits": full_scale})


def test_driver_section_validates_what_a_lab_fills_in():
    config = WorkerConfig.model_validate({"hardware": DRIVER})
    assert isinstance(config.hardware, DriverHardware) and config.geometry().name == "fifth-scale-left"
    for bad, match in ((dict(DRIVER, preset="uiuc"), "unknown box preset"),
                       (dict(DRIVER, driver="../evil"), "pattern"),
                       (dict(DRIVER, channels={**DRIVER["channels"], "strokes": ["ai0"] * 6}), "distinct"),
                       (dict(DRIVER, channels={**DRIVER["channels"], "emergency_stop": ""}), "at least 1"),
                       (dict(DRIVER, units={**DRIVER["units"], "force_n_per_unit": [890.0] * 5 + [0.0]}),
                        "gain of zero"),
                       (dict(DRIVER, specimen={"kind": "rc-pier"}), "specimen")):
        with pytest.raises(ValidationError, match=match):
            WorkerConfig.model_validate({"hardware": bad})


def test_factory_builds_the_simulated_box_in_process():
    hardware = SimulatedHardware(specimen=SpecimenModel(kind="none"))
    daq = factory.build_daq(hardware, 500.0)
    assert isinstance(daq, SimulatedDaq) and isinstance(daq, Daq)
    assert daq.period_s == pytest.approx(0.002) and daq.pressure is Pressure.OFF
    assert daq.box.config.specimen.kind == "none"


def test_factory_places_the_plant():
    auto = SimulatedHardware()
    assert factory.plant_placement(auto, "realtime") == "process"
    assert factory.plant_placement(auto, "virtual") == "inprocess"
    assert factory.plant_placement(SimulatedHardware(plant="inprocess"), "realtime") == "inprocess"
    assert factory.plant_placement(auto, "realtime", "inprocess") == "inprocess"
    with pytest.raises(ValueError, match="real time"):
        factory.plant_placement(SimulatedHardware(plant="process"), "virtual")
    with pytest.raises(ValueError, match="plant link"):
        factory.build_daq(auto, 1000.0, clock="realtime")


def test_factory_refuses_a_driver_not_installed():
    hardware = DriverHardware.model_validate(DRIVER)
    with pytest.raises(factory.NoDriverInstalled, match="no driver installed for hardware driver 'acme-pxi'"):
        factory.build_daq(hardware, 1000.0)
    with pytest.raises(ValueError, match="--plant process: a plant is simulated hardware"):
        factory.build_daq(hardware, 1000.0, plant="process")


class _Complete:
    """Every member of ``Daq``, nothing behind them."""

    period_s = 0.001
    pressure = Pressure.OFF

    def read_strokes(self):
        return [0.0] * 6

    read_forces = read_servo_errors = read_strokes

    def write_commands(self, strokes_m):
        pass

    def set_pressure(self, state):
        pass

    def emergency_stop(self):
        pass

    def tick(self):
        return 0.0

    def advance_to(self, time_s):
        pass


class _Incomplete:
    period_s = 0.001

    def read_strokes(self):
        return [0.0] * 6


def _installed(monkeypatch, target: str) -> None:
    """An entry point ``acme-pxi`` in the drivers' group loading ``target``."""
    entry = EntryPoint("acme-pxi", target, factory.DRIVER_GROUP)
    monkeypatch.setattr(factory, "entry_points",
                        lambda group, name=None: [e for e in [entry] if e.group == group and name in (None, e.name)])


def open_complete(hardware, rate_hz):
    return _Complete()


def open_incomplete(hardware, rate_hz):
    return _Incomplete()


def test_factory_loads_an_installed_driver_and_checks_its_daq(monkeypatch):
    hardware = DriverHardware.model_validate(DRIVER)
    _installed(monkeypatch, f"{__name__}:open_complete")
    assert isinstance(factory.build_daq(hardware, 1000.0), _Complete)
    _installed(monkeypatch, f"{__name__}:open_incomplete")
    with pytest.raises(factory.DriverError, match="lacks part of the Daq interface"):
        factory.build_daq(hardware, 1000.0)


def test_worker_with_a_driver_configuration_exits_clearly(tmp_path, capsys):
    path = tmp_path / "worker-config.json"
    path.write_text(json.dumps({"hardware": DRIVER}))
    code = worker_main(["--config", str(path), "--clock", "virtual", "--socket", str(tmp_path / "w.sock"),
                        "--shm", f"lbcb-test-driver-{tmp_path.name[-8:]}", "--journal", str(tmp_path / "j")])
    assert code == 2
    assert "no driver installed for hardware driver 'acme-pxi'" in capsys.readouterr().err
    assert not (tmp_path / "w.sock").exists() and not (tmp_path / "j").exists()     # nothing was started


def test_the_worker_keeps_the_plant_where_the_configuration_says(tmp_path):
    path = tmp_path / "worker-config.json"
    path.write_text(json.dumps({"hardware": {"kind": "simulated", "plant": "inprocess",
                                             "specimen": {"kind": "none"}}, "heartbeat_timeout_s": 0}))
    shm = f"lbcb-test-plant-{tmp_path.name[-8:]}"
    code = worker_main(["--config", str(path), "--clock", "realtime", "--seconds", "0.05", "--rt-priority", "0",
                        "--socket", str(tmp_path / "w.sock"), "--shm", shm, "--journal", str(tmp_path / "j")])
    assert code == 0
    assert not Path(f"/dev/shm/{shm}-plant").exists()       # no plant link: the box ran in the worker
