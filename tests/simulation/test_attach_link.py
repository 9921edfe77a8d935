"""Attaching the specimen through the DAQ: the in-process simulated DAQ and a
plant running behind a plant link (fields 18 and 51), here stepped by a thread
of the test instead of its own process."""

from __future__ import annotations

import threading
import uuid

import numpy as np
import pytest

from control_worker.hardware import plant_link
from control_worker.hardware.plant_link import PlantDaq
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.plant_process import Plant, create_link

SKEW_M = (1.5e-3, -1.2e-3, 1.8e-3, -1.0e-3, 0.8e-3, 1.6e-3)


def _box(attached: bool = False) -> SimulatedBox:
    return SimulatedBox(SimulatedBoxConfig(initial_strokes_m=SKEW_M,
                                           specimen=SpecimenModel(kind="rc-pier", attached=attached)))


def test_the_simulated_daq_attaches_at_its_plant_time():
    daq = SimulatedDaq(_box())
    for _ in range(30):
        daq.tick()
    assert daq.attach_specimen() == pytest.approx(0.03)
    assert daq.box.specimen_attached
    with pytest.raises(RuntimeError, match="already attached"):
        daq.attach_specimen()


@pytest.fixture
def linked_plant():
    """A plant behind a fresh link, stepped every 0.2 ms by a thread."""
    name = f"lbcb-test-attach-{uuid.uuid4().hex[:8]}"
    shm, values = create_link(name)
    plant = Plant(_box(), values, 1000.0)
    stop = threading.Event()

    def run():
        while not stop.wait(2e-4):
            plant.step()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    daq = PlantDaq(name)
    try:
        yield plant, daq
    finally:
        stop.set()
        thread.join()
        daq.close()
        del values
        shm.close()
        shm.unlink()


def test_a_plant_reports_its_specimen_detached_until_asked(linked_plant):
    plant, daq = linked_plant
    assert plant.values[plant_link.ATTACHED_AT] == -1.0
    attached_at = daq.attach_specimen(timeout_s=2.0)
    assert plant.box.specimen_attached
    assert attached_at == plant.box.attach_events[0].time_s >= 0.0
    assert np.abs(plant.box.loads).max() < 1e-3      # the oil gives by 1e-13 m while the plant runs
    with pytest.raises(RuntimeError, match="already attached"):
        daq.attach_specimen()
    assert len(plant.box.attach_events) == 1


def test_a_plant_whose_specimen_is_attached_at_power_up_says_so():
    values = np.zeros(plant_link.SIZE)
    values[1] = plant_link.VERSION
    plant = Plant(_box(attached=True), values, 1000.0)
    assert values[plant_link.ATTACHED_AT] == 0.0
    values[plant_link.ATTACH_REQUEST] += 1              # a request anyway: refused, nothing changes
    plant.step()
    assert len(plant.box.attach_events) == 1 and values[plant_link.ATTACHED_AT] == 0.0
