"""The viser server behind the backend: started and stopped with it, its scene fed from telemetry.

viser runs its own thread, event loop and websocket server (DESIGN §10), bound
to 127.0.0.1 only and open only to the backend's ``/viser`` relays
(:mod:`backend.viser_view.routes`): each connects with a one-time ticket that
viser's server checks (:mod:`backend.viser_view.gate`), at most
:data:`MAX_VIEWERS` at once; browsers go through the relay, after the login.
The scene is moved by a thread of its own at :data:`UPDATE_RATE_HZ`, from the
telemetry hub's latest snapshot, so none of viser's work runs on the backend's
event loop (which carries the e-stops); with nobody watching it updates
nothing. An update is sent only when what is drawn changed: the measured or
target pose moved beyond the sensors' noise (:meth:`RigPose.near`), a colour
level changed, a viewer is new or changed its display settings, or
:data:`KEEPALIVE_S` passed since the last one; a box at rest costs the viewers
no messages (the simulated LVDTs' noise alone moved every node 20 times a
second). When the worker's configuration changes the box or the control point,
the scene is built again. A station of several boxes is drawn whole, each box
at its placement from its own worker's configuration and telemetry, with the
specimen between them (:mod:`backend.viser_view.station_scene`); one box is
drawn as it always was.

The rig's geometry is one scene shared by every viewer; the display settings
(actuator colour by stroke or force usage, the specimen's exaggeration) are
each viewer's own (:mod:`backend.viser_view.client_display`): controls in its
own panel, changing its own barrels and specimen only. They command nothing.
An update costs the shared nodes once plus each viewer's nodes, hence the cap
on viewers (measured in ``tests/backend/test_viser_view.py``).
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import viser

from backend.viser_view.client_display import ClientDisplay
from backend.viser_view.gate import Gate, guarding
from backend.viser_view.message_filter import Control
from backend.viser_view.scene import RigLayout, RigPose, RigScene
from backend.viser_view.station_scene import (Freshness, StationLayout, StationPose, StationScene, draws_station,
                                              station_snapshots)
from control_worker.worker.config import WorkerConfig

log = logging.getLogger(__name__)

UPDATE_RATE_HZ = 20.0
KEEPALIVE_S = 2.0            # the latest pose is sent at least this often, moved or not
MAX_VIEWERS = 6              # ~1 ms of CPU per viewer an update (plus ~2 ms shared): 8 ms of the 50 ms period
LOOPBACK = "127.0.0.1"


class ViserView:
    """The viser server, the rig scene it shows and each viewer's display settings.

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
    max_viewers : int
        The most viewers connected at once.
    station : callable or None
        Returns the running station (``backend.runtime.station.Station``) or None. A
        station of several boxes, or with a specimen of its own, is drawn whole
        (:mod:`backend.viser_view.station_scene`): each box from its own configuration
        and telemetry, ``config`` and ``status`` unused; otherwise the one box.
    """

    def __init__(self, port: int, config: Callable[[], WorkerConfig], status: Callable[[], dict | None],
                 update_rate_hz: float = UPDATE_RATE_HZ, max_viewers: int = MAX_VIEWERS,
                 station: Callable[[], object | None] | None = None):
        if not 0 <= port <= 65535:
            raise ValueError(f"{port} is not a port number (0-65535)")
        if not update_rate_hz > 0:
            raise ValueError("the scene's update rate must be positive, Hz")
        self.requested_port = port
        self.config = config
        self.status = status
        self.station = station
        self.freshness = Freshness()                # a station box's snapshot left unchanged: missing
        self.period_s = 1.0 / update_rate_hz
        self.gate = Gate(max_viewers)
        self.refused: Counter[str] = Counter()      # browser messages the relays dropped, by reason
        self.server: viser.ViserServer | None = None
        self.scene: RigScene | StationScene | None = None
        self._layout_key: tuple | None = None
        self._displays: dict[int, ClientDisplay] = {}       # viser client id -> its display settings
        self._client_of_ticket: dict[str, int] = {}      # a relay's ticket -> the viser client it carries
        self._ticket_of_client: dict[int, str] = {}
        self._lock = threading.Lock()               # one scene change at a time (thread, GUI callbacks)
        self._drawn: RigPose | StationPose | None = None        # the pose the shared nodes show
        self._drawn_version = 0                    # counts the poses drawn (a viewer's nodes show one)
        self._drawn_at = -float("inf")             # when it was drawn (time.monotonic, s)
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

    @property
    def max_viewers(self) -> int:
        return self.gate.capacity

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        """Start viser on 127.0.0.1 behind the gate, build the scene and start the update thread."""
        # viser prints a banner with its own URL on stdout; that URL has no login in
        # front of it and is not the one to use, so it is logged as internal instead.
        with contextlib.redirect_stdout(io.StringIO()), guarding(self.gate):
            self.server = viser.ViserServer(host=LOOPBACK, port=self.requested_port, label="LBCB",
                                            verbose=False)
        log.info("viser scene server on %s:%d (internal: browsers use /viser/ on the backend)",
                 LOOPBACK, self.server.get_port())
        self.server.scene.set_up_direction("-z")          # +z points down toward the specimen
        self.rebuild_if_changed()
        self.server.on_client_connect(self._client_connected)   # the scene is there for the first one
        self.server.on_client_disconnect(self._client_left)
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

    # ---- the relays ----------------------------------------------------------------------
    def take_seat(self) -> str | None:
        """A ticket for one relay to connect to viser with, or None with :attr:`max_viewers` out."""
        return self.gate.issue()

    def leave(self, ticket: str) -> None:
        """The relay holding ``ticket`` has ended."""
        self.gate.withdraw(ticket)

    def display_control(self, ticket: str, uuid: str) -> Control | None:
        """The display control ``uuid`` of the viser client the relay holding ``ticket`` carries,
        or None (another client's, not a display control, or no such client yet)."""
        display = self._displays.get(self._client_of_ticket.get(ticket, -1))
        return None if display is None else display.control(uuid)

    def _client_connected(self, client) -> None:
        """A viser client's first camera message: its own controls and nodes (on viser's
        thread pool)."""
        # Which relay it is, from the ticket in its handshake: viser's ClientHandle does not
        # give the handshake's headers, its websocket server's connection does.
        connection = self.server._websock_server._live_connections.get(client.client_id)   # noqa: SLF001
        ticket = None if connection is None else self.gate.ticket_in(connection.request.headers)
        with self._lock:
            self._displays[client.client_id] = ClientDisplay(client, self.scene.layout, self._lock)
        if ticket is not None:
            self._ticket_of_client[client.client_id] = ticket
            self._client_of_ticket[ticket] = client.client_id
        # The disconnect callback may have run already (this one waited for the pool):
        # viser unlists a client before its disconnect callbacks, so this sees it gone.
        if client.client_id not in self.server.get_clients():
            self._forget(client.client_id)

    async def _client_left(self, client) -> None:
        """On viser's event loop (its thread pool is shut down first when viser stops)."""
        self._forget(client.client_id)

    def _forget(self, client_id: int) -> None:
        # Single dict operations, atomic: the update thread walks a copy of the displays.
        self._displays.pop(client_id, None)
        ticket = self._ticket_of_client.pop(client_id, None)
        if ticket is not None:
            self._client_of_ticket.pop(ticket, None)

    # ---- the scene -----------------------------------------------------------------------
    def viewers(self) -> int:
        """How many browsers show the scene now."""
        return 0 if self.server is None else len(self.server.get_clients())

    def _drawn_station(self):
        """The running station when it is drawn as one (:func:`draws_station`), else None."""
        station = None if self.station is None else self.station()
        return station if station is not None and draws_station(station) else None

    def _layout(self) -> RigLayout | StationLayout:
        station = self._drawn_station()
        return RigLayout.from_config(self.config()) if station is None else StationLayout.of_station(station)

    def _snapshot(self) -> dict | None:
        """The latest telemetry: the one box's snapshot (or None), or a station's per box."""
        station = self._drawn_station()
        return self.status() if station is None else self.freshness.live(station_snapshots(station))

    def rebuild_if_changed(self) -> bool:
        """Build the scene again if a box, its control point or specimen, a placement or
        the station's specimen changed."""
        layout = self._layout()
        if layout.key() == self._layout_key:
            return False
        with self._lock:
            self.server.scene.reset()
            self.server.scene.set_up_direction("-z")
            self.scene = layout.scene_for(self.server.scene)
            self.scene.build()
            for display in list(self._displays.values()):
                display.rebuild(layout)
            self._layout_key = layout.key()
            self._aim_camera(layout)
        return True

    def refresh(self) -> bool:
        """One scene update from the latest status; False when there is none (a station's
        boxes without any are drawn grey).

        The shared nodes move only when the pose is not :meth:`RigPose.near` the one
        drawn, or :data:`KEEPALIVE_S` has passed; a viewer's own nodes move with them,
        and also when that viewer is new or changed its colour mode or exaggeration."""
        layout_changed = self.rebuild_if_changed()
        snapshot = self._snapshot()
        with self._lock:
            pose = self.scene.layout.pose_from(snapshot)
            if pose is None:
                return False
            now = time.monotonic()
            if (layout_changed or self._drawn is None or self._drawn.layout is not pose.layout
                    or now - self._drawn_at >= KEEPALIVE_S or not pose.near(self._drawn)):
                # atomic: a scope's messages of one update go out together, viser's loop woken once
                with self.server.atomic():
                    self.scene.update(pose)
                self._drawn, self._drawn_at = pose, now
                self._drawn_version += 1
            for display in list(self._displays.values()):
                if display.shows(self._drawn_version):
                    continue
                with display.client.atomic():
                    display.update(self._drawn, self._drawn_version)
        return pose.present

    def _run(self) -> None:
        """Update at ``period_s`` intervals on a fixed schedule (an update's own time is not
        added to the period), whenever somebody watches."""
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

    def _aim_camera(self, layout: RigLayout | StationLayout) -> None:
        size, centre = layout.size_m, layout.centre_m
        camera = self.server.initial_camera
        camera.look_at = tuple(centre)
        camera.position = tuple(centre + size * np.array((0.75, -0.95, -0.55)))
        camera.up = (0.0, 0.0, -1.0)
