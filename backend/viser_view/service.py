"""The viser server behind the backend: started and stopped with it, its scene fed from telemetry.

viser runs its own thread, event loop and websocket server (DESIGN §10), bound
to 127.0.0.1 only: browsers reach it through the backend's ``/viser`` proxy
(:mod:`backend.viser_view.routes`), after the login. The scene is moved by a
thread of its own at :data:`UPDATE_RATE_HZ`, from the telemetry hub's latest
snapshot, so none of viser's work runs on the backend's event loop (which
carries the e-stops); with nobody watching it updates nothing. When the
worker's configuration changes the box or the control point, the scene is
built again.

Two display settings are viser GUI controls in the 3D view's own panel: the
actuator colour (stroke or force usage) and the specimen's exaggeration. They
are shared by everybody watching (the scene is one), and they command nothing.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import viser

from backend.viser_view.colours import AMBER_AT, RED_AT
from backend.viser_view.scene import RigLayout, RigScene
from control_worker.worker.config import WorkerConfig

log = logging.getLogger(__name__)

UPDATE_RATE_HZ = 20.0
LOOPBACK = "127.0.0.1"
DEFAULT_EXAGGERATION = 10.0
_MODE_LABELS = {"stroke usage": "stroke", "force usage": "force"}


class ViserView:
    """The viser server and the rig scene it shows.

    Parameters
    ----------
    port : int
        The loopback port viser binds; 0 picks a free one (a busy one moves to the next).
    config : callable
        Returns the worker's configuration in force (the box, control point, specimen).
    status : callable
        Returns the latest telemetry snapshot (a dict of signals) or None.
    update_rate_hz : float
        Scene updates per second while somebody watches.
    """

    def __init__(self, port: int, config: Callable[[], WorkerConfig], status: Callable[[], dict | None],
                 update_rate_hz: float = UPDATE_RATE_HZ):
        if not 0 <= port <= 65535:
            raise ValueError(f"{port} is not a port number (0-65535)")
        if not update_rate_hz > 0:
            raise ValueError("the scene's update rate must be positive, Hz")
        self.requested_port = port
        self.config = config
        self.status = status
        self.period_s = 1.0 / update_rate_hz
        self.mode = "stroke"
        self.exaggeration = DEFAULT_EXAGGERATION
        self.server: viser.ViserServer | None = None
        self.scene: RigScene | None = None
        self._layout_key: tuple | None = None
        self._colour_by = self._exaggeration_slider = None      # the viser GUI controls
        self._lock = threading.Lock()               # one scene change at a time (thread, GUI callbacks)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The port viser listens on (127.0.0.1)."""
        if self.server is None:
            raise RuntimeError("the viser server is not running")
        return self.server.get_port()

    @property
    def protocol(self) -> str:
        """The websocket subprotocol viser's client asks for, ``viser-v<version>``."""
        return f"viser-v{viser.__version__}"

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        """Start viser on 127.0.0.1, build the scene and start the update thread."""
        # viser prints a banner with its own URL on stdout; that URL has no login in
        # front of it and is not the one to use, so it is logged as internal instead.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=LOOPBACK, port=self.requested_port, label="LBCB",
                                            verbose=False)
        log.info("viser scene server on %s:%d (internal: browsers use /viser/ on the backend)",
                 LOOPBACK, self.server.get_port())
        self.server.scene.set_up_direction("-z")          # +z points down toward the specimen
        self._add_controls()
        self.rebuild_if_changed()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="viser-scene", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the update thread and the viser server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
            self.server = None

    # ---- the scene -----------------------------------------------------------------------
    def viewers(self) -> int:
        """How many browsers show the scene now."""
        return 0 if self.server is None else len(self.server.get_clients())

    def rebuild_if_changed(self) -> bool:
        """Build the scene again if the worker's box, control point or specimen changed."""
        layout = RigLayout.from_config(self.config())
        if layout.key() == self._layout_key:
            return False
        with self._lock:
            self.server.scene.reset()
            self.server.scene.set_up_direction("-z")
            self.scene = RigScene(self.server.scene, layout)
            self.scene.build()
            self.scene.show_exaggeration(self.exaggeration)
            self._layout_key = layout.key()
            self._aim_camera(layout)
        return True

    def refresh(self) -> bool:
        """One scene update from the latest status; False when there is none."""
        self.rebuild_if_changed()
        snapshot = self.status()
        if snapshot is None:
            return False
        with self._lock:
            self.scene.update_from_status(snapshot, self.mode, self.exaggeration)
        return True

    def _run(self) -> None:
        """Update at ``period_s`` intervals on a fixed schedule (an update's own time, ~10 ms,
        is not added to the period), whenever somebody watches."""
        due = time.monotonic()
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            due = max(due + self.period_s, time.monotonic())     # late: start afresh, never burst
            if self.viewers() == 0:
                continue                            # nobody watching: nothing to send
            try:
                self.refresh()
            except Exception:  # noqa: BLE001 - the view must outlive a bad snapshot or configuration
                log.exception("the 3D scene could not be updated; trying again in 1 s")
                self._stop.wait(1.0)

    def _aim_camera(self, layout: RigLayout) -> None:
        size, centre = layout.size_m, layout.centre_m
        camera = self.server.initial_camera
        camera.look_at = tuple(centre)
        camera.position = tuple(centre + size * np.array((0.75, -0.95, -0.55)))
        camera.up = (0.0, 0.0, -1.0)

    # ---- display settings (viser GUI) ------------------------------------------------
    def _add_controls(self) -> None:
        gui = self.server.gui
        colour_by = gui.add_dropdown("Colour by", tuple(_MODE_LABELS), initial_value="stroke usage",
                                     hint="actuator colour: |stroke| / half stroke or |force| / rated force")
        gui.add_markdown(f"green: unused · amber: {AMBER_AT:.0%} · red: ≥ {RED_AT:.0%}")
        exaggeration = gui.add_slider("Specimen ×", min=1.0, max=100.0, step=1.0,
                                      initial_value=DEFAULT_EXAGGERATION,
                                      hint="factor on the specimen's lateral deformation as drawn")

        self._colour_by, self._exaggeration_slider = colour_by, exaggeration

        @colour_by.on_update
        def _(_event) -> None:
            self.set_mode(_MODE_LABELS[colour_by.value])

        @exaggeration.on_update
        def _(_event) -> None:
            self.set_exaggeration(float(exaggeration.value))

    def set_mode(self, mode: str) -> None:
        """Colour the actuators by ``"stroke"`` or ``"force"`` usage."""
        if mode not in _MODE_LABELS.values():
            raise ValueError(f"colour mode must be one of {sorted(_MODE_LABELS.values())}, not {mode!r}")
        self.mode = mode
        label = next(label for label, value in _MODE_LABELS.items() if value == mode)
        if self._colour_by is not None and self._colour_by.value != label:
            self._colour_by.value = label                 # every panel shows the setting in force

    def set_exaggeration(self, factor: float) -> None:
        """The factor on the specimen's lateral deformation (1-100)."""
        if not 1.0 <= factor <= 100.0:
            raise ValueError("the exaggeration factor must be between 1 and 100")
        self.exaggeration = factor
        if self._exaggeration_slider is not None and self._exaggeration_slider.value != factor:
            self._exaggeration_slider.value = factor
        with self._lock:
            if self.scene is not None:
                self.scene.show_exaggeration(factor)
