"""Accepting or rejecting the worker's pending calibration.

The worker keeps the result of its ``calibrate`` plan pending. An admin who
holds control accepts it: the named configuration gets a new version whose
``calibration`` section is the result's ``calibration_after`` (the initial
lengths; after the full method also the pins and the LVDT gains), that
version is loaded into the worker (which then uses the new geometry, divides
its LVDT readings by the gains and drops the pending result), and a
``calibration-accept`` event records the section before and after, the
instrument frame the full method identified (an instrument property, kept
with the result, not in the box geometry) and the verification errors. The version is saved before the load: if the worker then
refuses it, the version exists but is not in use, the result stays pending,
and the refusal is the answer. Rejecting (an operator in control) discards the
pending result.
"""

from __future__ import annotations

import logging
from pathlib import Path

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from backend.db.models import Configuration, User
from backend.services import audit, configurations, control, runs, worker_settings
from control_worker.worker.client import WorkerError
from control_worker.worker.config import WorkerConfig

log = logging.getLogger(__name__)


class NoPendingCalibration(WorkerError):
    """The worker has no finished calibration waiting to be accepted."""

    def __init__(self, state: str):
        super().__init__("no-calibration", f"no calibration is pending (the worker's is {state!r})")


def pending(bridge) -> dict:
    """The worker's pending calibration; raises :class:`NoPendingCalibration`."""
    status = bridge.call("calibration_status", {})
    if status.get("state") != "pending":
        raise NoPendingCalibration(str(status.get("state")))
    return status


def accept(session: Session, bridge, user: User, current: WorkerConfig, name: str,
           path: Path) -> tuple[WorkerConfig, Configuration]:
    """Save the pending calibration into a new version of ``name`` and load it.

    Parameters
    ----------
    current : WorkerConfig
        The configuration in use (for the safety-change check and the audit).
    path : Path
        Where the configuration in use is written (``worker-config.json``).

    Returns
    -------
    (WorkerConfig, Configuration)
        The configuration now in use and the version saved.

    Raises
    ------
    NotInControl, NoPendingCalibration, ConfigurationNotFound, InvalidSettings
        Before anything changes.
    WorkerError, WorkerUnavailable, TimeoutError
        From the bridge.
    """
    control.require_control(session, user)
    result = pending(bridge)
    found = configurations.get(session, name)
    after = result.get("calibration_after") or {"initial_lengths_m": result["initial_lengths_after_m"]}
    new = worker_settings.validate({**found.document, "calibration": after})
    worker_settings.check_change(user, current, new)
    saved = configurations.save(session, name, new.model_dump(mode="json"), user=user,
                                comment="external calibration accepted")
    loaded = worker_settings.load_into_worker(session, bridge, user, current, new,
                                              f"configuration {saved.name} v{saved.version}", path)
    before = None if current.calibration is None else current.calibration.model_dump(mode="json")
    _audit(session, user, "calibration-accept",
           f"{user.username} accepted the calibration into {saved.name} v{saved.version}",
           {"name": saved.name, "version": saved.version, "method": result.get("method"),
            "before": {"calibration": before, "initial_lengths_m": result["initial_lengths_before_m"]},
            "after": {"calibration": after},
            "error_norm_before": result.get("error_norm_before"),
            "error_norm_after": result.get("error_norm_after"),
            "instrument_frame": result.get("instrument_frame"), "verification": _verification_summary(result)})
    return loaded, saved


def _verification_summary(result: dict) -> dict | None:
    """The before/after errors of the result's verification, % of full stroke per axis."""
    tables = result.get("verification")
    if tables is None:
        return None
    accuracy = tables["table_4_8_accuracy"]
    return {"axes": tables["axes"],
            "table_4_8_percent_full_stroke_before": accuracy["percent_full_stroke_before"],
            "table_4_8_percent_full_stroke_after": accuracy["percent_full_stroke_after"],
            "held_out_percent_full_stroke_before": tables["verification_percent_full_stroke_before"],
            "held_out_percent_full_stroke_after": tables["verification_percent_full_stroke_after"]}


def reject(session: Session, bridge, user: User) -> dict:
    """Discard the worker's pending calibration (audited as ``calibration-reject``).

    Raises :class:`NotInControl` unless ``user`` holds control, before anything changes.
    """
    control.require_control(session, user)
    answer = bridge.call("calibration_reject", {})
    _audit(session, user, "calibration-reject", f"{user.username} rejected the pending calibration", None)
    return answer


def _audit(session: Session, user: User, kind: str, message: str, data: dict | None) -> None:
    """Best effort: the worker has already acted; a failed write is logged."""
    try:
        audit.record(session, kind, message, user=user, run=runs.open_run(session), data=data)
    except SQLAlchemyError:
        session.rollback()
        log.exception("the audit %s by %s failed", kind, user.username)
