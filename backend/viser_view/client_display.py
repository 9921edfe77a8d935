"""One viewer's display settings: its own controls in viser's panel, and the nodes they change.

Each viser client gets, when it connects, controls in its own panel
(``client.gui``): a dropdown, colour by stroke or force usage, a note on the
colours and a slider, the specimen's exaggeration (1-100); and its own barrels
and specimen (``client.scene``, :class:`~backend.viser_view.scene.DisplayScene`, or a
station's :class:`~backend.viser_view.station_scene.StationDisplay`).
Its controls change its own nodes only: what other viewers see stays as they
set it, and nothing here commands the rig. :meth:`ClientDisplay.control` tells
the relay which control uuids are this client's and which values they take
(:mod:`backend.viser_view.message_filter`).
"""

from __future__ import annotations

import threading

from backend.viser_view.colours import AMBER_AT, RED_AT
from backend.viser_view.message_filter import Control
from backend.viser_view.scene import DisplayScene, RigLayout, RigPose
from backend.viser_view.station_scene import StationDisplay, StationLayout, StationPose

MODE_LABELS = {"stroke usage": "stroke", "force usage": "force"}
EXAGGERATION_RANGE = (1.0, 100.0)
DEFAULT_EXAGGERATION = 10.0


class ClientDisplay:
    """A viser client's display controls and its own nodes.

    Parameters
    ----------
    client : viser.ClientHandle
    layout : RigLayout or StationLayout
        The layout the shared scene is built for.
    lock : threading.Lock
        The view's: one scene change at a time (the update thread, GUI callbacks).
        Made with it held.
    """

    def __init__(self, client, layout: RigLayout | StationLayout, lock: threading.Lock):
        self.client = client
        self.mode, self.exaggeration = "stroke", DEFAULT_EXAGGERATION
        self._lock = lock
        gui = client.gui
        self.colour_by = gui.add_dropdown("Colour by", tuple(MODE_LABELS), initial_value="stroke usage",
                                          hint="actuator colour: |stroke| / half stroke or |force| / rated force")
        gui.add_markdown(f"green: unused · amber: {AMBER_AT:.0%} · red: ≥ {RED_AT:.0%}")
        low, high = EXAGGERATION_RANGE
        self.slider = gui.add_slider("Specimen ×", min=low, max=high, step=1.0, initial_value=DEFAULT_EXAGGERATION,
                                     hint="factor on the specimen's lateral deformation as drawn (this view only)")
        self._controls = {self.colour_by._impl.uuid: Control(options=tuple(MODE_LABELS)),
                          self.slider._impl.uuid: Control(minimum=low, maximum=high)}
        self.nodes: DisplayScene | StationDisplay = layout.display_for(client.scene)
        self.nodes.build(self.exaggeration)
        self._drawn: tuple | None = None       # (pose version, mode, exaggeration) its nodes show

        @self.colour_by.on_update
        def _(_event) -> None:
            self.set_mode(MODE_LABELS[self.colour_by.value])

        @self.slider.on_update
        def _(_event) -> None:
            self.set_exaggeration(float(self.slider.value))

    def control(self, uuid: str) -> Control | None:
        """This client's display control with ``uuid`` (what it may be set to), or None."""
        return self._controls.get(uuid)

    def set_mode(self, mode: str) -> None:
        """Colour this client's actuators by ``"stroke"`` or ``"force"`` usage."""
        if mode not in MODE_LABELS.values():
            raise ValueError(f"colour mode must be one of {sorted(MODE_LABELS.values())}, not {mode!r}")
        self.mode = mode
        label = next(label for label, value in MODE_LABELS.items() if value == mode)
        if self.colour_by.value != label:
            self.colour_by.value = label                   # the panel shows the setting in force

    def set_exaggeration(self, factor: float) -> None:
        """The factor on the specimen's lateral deformation in this client's view (1-100)."""
        low, high = EXAGGERATION_RANGE
        if not low <= factor <= high:
            raise ValueError(f"the exaggeration factor must be between {low:g} and {high:g}")
        self.exaggeration = factor
        if self.slider.value != factor:
            self.slider.value = factor
        with self._lock:
            self.nodes.show_exaggeration(factor)

    def rebuild(self, layout: RigLayout | StationLayout) -> None:
        """Build this client's nodes again for a new layout (call with the view's lock held)."""
        self.nodes.remove()
        self.nodes = layout.display_for(self.client.scene)
        self.nodes.build(self.exaggeration)
        self._drawn = None

    def shows(self, version: int) -> bool:
        """Whether its nodes show pose ``version`` in its current settings (nothing to send)."""
        return self._drawn == (version, self.mode, self.exaggeration)

    def update(self, pose: RigPose | StationPose, version: int = 0) -> None:
        """Move and colour this client's nodes to ``pose`` (the view's pose ``version``;
        call with the view's lock held)."""
        self.nodes.update(pose, self.mode, self.exaggeration)
        self._drawn = (version, self.mode, self.exaggeration)
