"""Limits as configuration: tight preset defaults, validation, the worker using them."""

from __future__ import annotations

import math
import uuid

import numpy as np
import pytest
from pydantic import ValidationError

from control_worker.geometry import PRESETS, preset
from control_worker.limit_settings import BandSettings, LimitSettings
from control_worker.limits import LimitAction
from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import CommandError, Worker


def fifth() -> LimitSettings:
    return LimitSettings.for_preset("fifth-scale-left")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_has_defaults_within_its_ratings(name):
    geometry = preset(name)
    settings = LimitSettings.for_preset(name)
    limits = settings.build(geometry)
    assert np.all(limits.stroke.upper < geometry.stroke_limit_m)
    assert np.all(limits.force.upper <= 0.9 * geometry.force_capacity_n + 1e-9)
    assert np.all(limits.displacement.upper[:3] <= 0.5 * geometry.stroke_limit_m[0] + 1e-12)
    assert np.allclose(limits.displacement.upper[3:], math.radians(5.0))


def test_fifth_scale_defaults_are_tight():
    limits = fifth().build(preset("fifth-scale-left"))
    assert limits.displacement.upper[:3] == pytest.approx([0.0254] * 3)        # ±25.4 mm, not ±254 mm
    assert limits.displacement.upper[3] == pytest.approx(math.radians(5.0))     # ±5°, not ±20°
    assert limits.force.upper == pytest.approx([4003.2] * 6)                    # 90 % of 4448 N
    assert np.all(limits.load.upper[:3] < 2e4)                                  # not 44 kN
    assert np.all(limits.stroke.lower == -limits.stroke.upper)


def _changed(**changes) -> dict:
    document = fifth().model_dump(mode="json")
    document.update(changes)
    return document


@pytest.mark.parametrize("document", [
    _changed(stroke={"lower": [0.01] * 6, "upper": [0.01] * 6}),                        # lower == upper
    _changed(stroke={"lower": [0.0] * 6, "upper": [-0.01] * 6}),                        # inverted
    _changed(increment_stroke=[0.01, 0.01, 0.01, 0.01, 0.01, 0.0]),                     # not positive
    _changed(increment_cartesian=[-0.01] * 6),
    _changed(following_error_m=0.0),
    _changed(following_error_time_s=-1.0),
    _changed(force={"lower": [-1e3] * 6, "upper": [float("nan")] * 6}),                # NaN
    _changed(force={"lower": [-1e3] * 6, "upper": [float("inf")] * 6}),                # Inf
    _changed(stroke={"lower": [-0.01] * 5, "upper": [0.01] * 5}),                       # five numbers
    _changed(sensor_action="indicate"),
    _changed(speed=3.0),                                                               # unknown field
    _changed(load={"lower": [-1.0] * 6, "upper": [1.0] * 6, "action": "explode"}),
])
def test_invalid_settings_are_refused(document):
    with pytest.raises(ValidationError):
        LimitSettings.model_validate(document)


def test_settings_are_frozen():
    with pytest.raises(ValidationError):
        fifth().following_error_m = 1.0


@pytest.mark.parametrize("field, value", [
    ("stroke", {"lower": [-0.06] * 6, "upper": [0.06] * 6}),       # X is ±50.8 mm, Y/Z ±25.4 mm
    ("force", {"lower": [-5000.0] * 6, "upper": [5000.0] * 6}),    # rated 4448 N
    ("increment_stroke", [0.2] * 6),                               # beyond the full stroke
])
def test_a_configuration_beyond_the_box_ratings_is_refused(field, value):
    with pytest.raises(ValidationError, match=field):
        WorkerConfig(limits=_changed(**{field: value}))


def test_heartbeat_timeout_has_a_floor_but_zero_disables():
    assert WorkerConfig(heartbeat_timeout_s=0).heartbeat_timeout_s == 0
    assert WorkerConfig(heartbeat_timeout_s=0.5).heartbeat_timeout_s == 0.5
    for too_short in (0.001, 0.2):
        with pytest.raises(ValidationError, match="at least"):
            WorkerConfig(heartbeat_timeout_s=too_short)


# ---- in the worker ----------------------------------------------------------------------------
@pytest.fixture
def make_worker(tmp_path):
    made = []

    def make(config: WorkerConfig) -> Worker:
        tag = uuid.uuid4().hex[:8]
        worker = Worker(config, str(tmp_path / f"{tag}.sock"), f"lbcb-test-{tag}", tmp_path / tag,
                        clock="virtual")
        made.append(worker)
        return worker

    yield make
    for worker in made:
        worker.close()


def test_the_worker_uses_the_preset_defaults_and_the_configured_limits(make_worker):
    default = make_worker(WorkerConfig(heartbeat_timeout_s=0))
    assert default.runner.limits.displacement.upper[0] == pytest.approx(0.0254)
    narrow = _changed(displacement={"lower": [-0.003] * 3 + [-0.05] * 3, "upper": [0.003] * 3 + [0.05] * 3,
                                    "action": "stop"})
    configured = make_worker(WorkerConfig(heartbeat_timeout_s=0, limits=narrow))
    assert configured.runner.limits.displacement.upper[0] == pytest.approx(0.003)
    assert configured.runner.limits.displacement.action is LimitAction.STOP


def test_load_config_refuses_limits_the_present_state_violates_and_changes_nothing(make_worker):
    worker = make_worker(WorkerConfig(heartbeat_timeout_s=0))
    for _ in range(5):
        worker._tick(worker.clock.wait()[0])
    before_config, before_limits = worker.config, worker.runner.limits
    excluding_zero = _changed(displacement={"lower": [0.001, -0.01, -0.01, -0.05, -0.05, -0.05],
                                            "upper": [0.002, 0.01, 0.01, 0.05, 0.05, 0.05]})
    document = WorkerConfig(heartbeat_timeout_s=0, limits=excluding_zero).model_dump(mode="json")
    with pytest.raises(CommandError) as refused:
        worker._load_config({"config": document})
    assert refused.value.code == "limits-violated"
    message = str(refused.value)
    assert "cartesian-displacement x" in message and "beyond 0.001" in message
    assert worker.config is before_config and worker.runner.limits is before_limits

    within = _changed(displacement={"lower": [-0.002] * 3 + [-0.05] * 3, "upper": [0.002] * 3 + [0.05] * 3})
    document = WorkerConfig(heartbeat_timeout_s=0, limits=within).model_dump(mode="json")
    assert worker._load_config({"config": document}) == {"loaded": True}
    assert worker.runner.limits.displacement.upper[0] == pytest.approx(0.002)
    assert worker.config.limits == LimitSettings.model_validate(within)


def test_band_settings_symmetric():
    band = BandSettings.symmetric([1.0] * 6, LimitAction.STOP)
    assert band.lower == (-1.0,) * 6 and band.action is LimitAction.STOP
