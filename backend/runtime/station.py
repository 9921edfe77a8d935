"""The station in the backend: where each box's files are, the station document on disk,
and each box's runtime (its worker's supervisor, bridge, step store, telemetry, archive).

A station is one to three boxes (``control_worker.station.config``). Box A keeps the
one-box names of everything (socket, shared memory, plant link, journal,
``worker-config.json``), so a data folder of one box is a station of one and nothing about
it changes. Boxes B and C add their id to each name. ``station.json`` in the data folder
holds the station's layout: its name, each box's placement, the specimen they share and
the hold-all policy; each box's worker configuration stays in its own file, which the
settings page and the configurations edit as for one box.

With more than one box the station has its shared block (``control_worker.station.link``:
the epoch every box's clock ticks from, the hold word an e-stop, trip or fault of one box
raises for all), created here before any worker starts, and on the real-time clock one
plant process simulating every box (``control_worker.simulation.station_plant``), started
before the workers so that each finds its plant link there.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.core.config import Settings
from backend.core.files import write_atomic
from backend.runtime.bridge import WorkerUnavailable
from control_worker.station.config import StationBox, StationConfig
from control_worker.station.frame import Frame
from control_worker.worker.client import WorkerError
from control_worker.worker.config import WorkerConfig

log = logging.getLogger(__name__)

STATION_FILE = "station.json"
#: The attributes of a box's runtime; box A's are the application's own (``app.state.bridge``...).
RUNTIME_ATTRIBUTES = ("supervisor", "bridge", "step_store", "telemetry", "archive", "worker_config")


class StationError(ValueError):
    """A station document that cannot run here (nothing was started or written)."""


class NoSuchBox(KeyError):
    """A box id the station does not have (its message names the boxes it has)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "no such box"


@dataclass(frozen=True)
class BoxPaths:
    """Where one box's worker listens, publishes, journals and keeps its configuration."""

    box_id: str
    socket_path: str
    shm_name: str
    journal_dir: Path
    config_path: Path
    log_path: Path

    @property
    def plant_link(self) -> str:
        return f"{self.shm_name}-plant"


def _digest(settings: Settings) -> str:
    return hashlib.sha1(str(settings.data_dir.resolve()).encode()).hexdigest()[:10]


def box_paths(settings: Settings, box_id: str) -> BoxPaths:
    """Box ``box_id``'s paths: box A's are the one-box names, B's and C's carry their id."""
    if box_id == "A":
        return BoxPaths("A", settings.socket_path, settings.shm_name, settings.journal_dir,
                        settings.worker_config_path, settings.data_dir / "worker.log")
    digest = _digest(settings)
    return BoxPaths(box_id, f"/tmp/lbcb-om-{digest}-{box_id}.sock", f"lbcb-om-{digest}-{box_id}",
                    settings.data_dir / f"journal-{box_id}", settings.data_dir / f"worker-config-{box_id}.json",
                    settings.data_dir / f"worker-{box_id}.log")


def station_link_name(settings: Settings) -> str:
    """The station's shared block (epoch, hold word)."""
    return f"{settings.shm_name}-station"


def station_path(settings: Settings) -> Path:
    return settings.data_dir / STATION_FILE


def _layout(station: StationConfig) -> dict:
    """The station document without the boxes' worker configurations (each in its own file)."""
    document = station.model_dump(mode="json")
    document["boxes"] = [{"id": box["id"], "placement": box["placement"]} for box in document["boxes"]]
    return document


def check_runnable(station: StationConfig, clock: str) -> None:
    """Refuse (StationError) a station this backend cannot run with ``clock``."""
    if station.coupled and clock != "realtime":
        raise StationError("a specimen shared by several boxes is simulated in one real-time plant process: "
                           "run the station with the real-time clock (serve --clock realtime)")
    if station.coupled:
        for box in station.boxes:
            if box.worker.hardware.kind == "simulated" and box.worker.hardware.plant == "inprocess":
                raise StationError(f"box {box.id}: a shared specimen's plant is its own process; "
                                   "hardware.plant 'inprocess' cannot share it")


def read_station(settings: Settings) -> StationConfig:
    """The station of this data folder: ``station.json`` with each box's configuration file;
    without ``station.json``, a station of one box A (``worker-config.json``, written with
    the defaults when missing, as for one box).

    Raises
    ------
    StationError
        ``station.json`` unreadable or invalid, or a box's configuration file missing.
    """
    from backend.services import worker_settings

    path = station_path(settings)
    if not path.exists():
        return StationConfig.of_one(worker_settings.read_or_create(settings.worker_config_path))
    try:
        layout = json.loads(path.read_text())
        boxes = []
        for box in layout.get("boxes", []):
            config_path = box_paths(settings, box["id"]).config_path
            if not config_path.exists():
                raise StationError(f"box {box['id']}: its configuration {config_path} is missing")
            boxes.append({**box, "worker": WorkerConfig.load(config_path).model_dump(mode="json")})
        return StationConfig.model_validate({**layout, "boxes": boxes})
    except StationError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise StationError(f"{path}: {exc}") from None


def install_station(settings: Settings, station: StationConfig) -> None:
    """Write ``station`` into the data folder: each box's configuration file, then
    ``station.json`` (both atomically). A station of one box A is written as one box,
    without ``station.json`` (a previous one removed)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    for box in station.boxes:
        write_atomic(box_paths(settings, box.id).config_path, box.worker.model_dump_json(indent=2))
    path = station_path(settings)
    if len(station.boxes) == 1 and station.boxes[0].id == "A" and station.specimen is None:
        path.unlink(missing_ok=True)
        return
    write_atomic(path, json.dumps(_layout(station), indent=2))


def _plant_running(link: str) -> bool:
    """Whether a live plant process is behind the plant link ``link``."""
    from control_worker.simulation.plant_process import PlantLinkError, attach, plant_alive

    try:
        shm, values = attach(link, ready=False)
    except PlantLinkError:
        return False
    try:
        return bool(plant_alive(values))
    finally:
        del values
        shm.close()


def box_view(state, box_id: str):
    """The application state as box ``box_id`` of its station sees it (:meth:`Station.view`);
    a state without a station is box A's alone. :class:`NoSuchBox` for any other box."""
    station = getattr(state, "station", None)
    if station is None:
        if box_id != "A":
            raise NoSuchBox(f"no box {box_id!r} here: this backend runs one box (A)")
        return state
    return station.view(state, box_id)


class BoxRuntime:
    """One box of the running station: its id, paths, placement and runtime objects.

    Box A's runtime objects are the application's own (``app.state.bridge``, ``.telemetry``,
    ``.worker_config``...), which every one-box route uses: they are read from there.
    """

    def __init__(self, box: StationBox, paths: BoxPaths, state=None):
        self.id = box.id
        self.paths = paths
        self.placement = box.placement
        self.frame = Frame(box.placement)
        self._state = state             # box A: the application's state
        self._own: dict = {"worker_config": box.worker}
        for name in RUNTIME_ATTRIBUTES[:-1]:
            self._own.setdefault(name, None)

    def __getattr__(self, name: str):
        if name in RUNTIME_ATTRIBUTES:
            own = self.__dict__["_own"]
            state = self.__dict__["_state"]
            return getattr(state, name) if state is not None else own[name]
        raise AttributeError(name)

    def __setattr__(self, name: str, value) -> None:
        if name in RUNTIME_ATTRIBUTES:
            if self.__dict__["_state"] is not None:
                setattr(self.__dict__["_state"], name, value)
            else:
                self.__dict__["_own"][name] = value
        else:
            super().__setattr__(name, value)


class BoxView:
    """One box seen as the application state the step functions read (``bridge``,
    ``telemetry``, ``worker_config``, ``step_store``... of that box), everything else
    (remote control, the commit writer, settings) the application's."""

    def __init__(self, state, box: BoxRuntime):
        self.__dict__["_state"], self.__dict__["box"] = state, box

    def __getattr__(self, name: str):
        if name in RUNTIME_ATTRIBUTES:
            return getattr(self.__dict__["box"], name)
        return getattr(self.__dict__["_state"], name)

    def __setattr__(self, name: str, value) -> None:
        if name in RUNTIME_ATTRIBUTES:
            setattr(self.__dict__["box"], name, value)
        else:
            setattr(self.__dict__["_state"], name, value)


#: What the overview shows of each box's ``status``.
_STATUS_KEYS = ("phase", "pressure", "balanced", "fault", "fault_reason", "steps", "time", "measured_pose",
                "watchdog_holding", "station")
STATUS_TIMEOUT_S = 1.0


def box_state(box: BoxRuntime) -> dict:
    """What the overview shows of one box: where it is, its worker's process and state
    (``status``, asked with a short timeout: a box that does not answer says so), its loads
    from its latest snapshot."""
    hardware = box.worker_config.hardware
    status = {"id": box.id, "placement": box.placement.model_dump(mode="json"),
              "preset": getattr(hardware, "preset", None), "hardware": hardware.kind,
              "control_point_m": list(box.worker_config.control_point_m),
              "connected": bool(box.bridge is not None and box.bridge.connected),
              "process": box.supervisor.state if box.supervisor is not None else "external",
              "worker": None, "error": None, "measured_load": None}
    try:
        answer = box.bridge.call("status", timeout_s=STATUS_TIMEOUT_S)
        status["worker"] = {key: answer.get(key) for key in _STATUS_KEYS}
    except (WorkerError, WorkerUnavailable, TimeoutError) as exc:
        status["error"] = f"the worker does not answer ({exc})"
    latest = box.telemetry.latest if box.telemetry is not None else None
    if latest is not None and "measured_load" in latest:
        status["measured_load"] = np.asarray(latest["measured_load"], dtype=float).reshape(-1)[:6].tolist()
    return status


class Station:
    """The running station: its layout, its boxes, its shared block (several boxes only)."""

    def __init__(self, config: StationConfig, settings: Settings, state):
        self.config = config
        self.settings = settings
        self.boxes: dict[str, BoxRuntime] = {
            box.id: BoxRuntime(box, box_paths(settings, box.id), state if box.id == "A" else None)
            for box in config.boxes}
        self.link = None                # control_worker.station.link.StationLink, several boxes only
        self.steps = 0                  # station steps sent since the start (their numbers)

    @property
    def ids(self) -> list[str]:
        return list(self.boxes)

    @property
    def several(self) -> bool:
        return len(self.boxes) > 1

    def box(self, box_id: str) -> BoxRuntime:
        """Box ``box_id``; :class:`NoSuchBox` (a KeyError) naming the station's boxes when it has none of that id."""
        if box_id not in self.boxes:
            raise NoSuchBox(f"no box {box_id!r} in this station (boxes: {', '.join(self.boxes)})")
        return self.boxes[box_id]

    def view(self, state, box_id: str) -> BoxView:
        return BoxView(state, self.box(box_id))

    def station_args(self, box_id: str) -> tuple[str, ...]:
        """The worker's station arguments: none for a station of one box. Each box's loop is
        pinned to a CPU of its own where there are enough (A the last, B the one before...):
        two real-time loops at one priority on one CPU would wait on each other's spin."""
        if not self.several:
            return ()
        cpus = os.cpu_count() or 1
        cpu = (cpus - 1 - self.ids.index(box_id)) % cpus
        return ("--station", station_link_name(self.settings), "--box", box_id, "--cpu", str(cpu))

    @property
    def hold_all(self) -> bool:
        return self.link.hold_all if self.link is not None else self.config.hold_all

    def set_hold_all(self, hold_all: bool) -> None:
        """Switch the hold-all policy: in the shared block (every worker reads it at once) and in
        ``station.json`` (the next start keeps it)."""
        self.link.hold_all = hold_all
        self.config = self.config.model_copy(update={"hold_all": hold_all})
        write_atomic(station_path(self.settings), json.dumps(_layout(self.full_document()), indent=2))

    def tick_now(self) -> int | None:
        """The station clock's present tick (several boxes on the real-time clock); None otherwise."""
        if self.link is None or self.settings.worker_clock != "realtime":
            return None
        return int(self.link.tick_now())

    def open_link(self) -> None:
        """Create the station's shared block (or attach to the one its running workers tick by)."""
        from control_worker.station.link import StationLink

        self.link = StationLink.create(station_link_name(self.settings), self.settings.worker_rate_hz,
                                       self.ids, self.config.hold_all)

    def close_link(self, unlink: bool) -> None:
        if self.link is None:
            return
        if unlink:
            self.link.unlink()
        self.link.close()
        self.link = None

    def plant_links(self) -> dict[str, str]:
        return {box_id: box.paths.plant_link for box_id, box in self.boxes.items()}

    def start_plant(self) -> bool:
        """On the real-time clock, start the station's plant process unless it runs (a backend
        restarted under running workers); True if started."""
        from control_worker.simulation.station_plant import spawn_station

        if any(_plant_running(link) for link in self.plant_links().values()):
            log.info("the station's plant process is already running; the workers find it")
            return False
        document = self.settings.data_dir / "station-plant.json"
        write_atomic(document, self.full_document().model_dump_json(indent=2))
        spawn_station(str(document), self.plant_links(), int(self.link.epoch_ns),
                      self.settings.worker_rate_hz)
        return True

    def stop_plant(self) -> None:
        from control_worker.simulation.plant_process import stop

        for link in self.plant_links().values():
            stop(link)

    def full_document(self) -> StationConfig:
        """The station with every box's configuration in force."""
        boxes = [StationBox(id=box.id, worker=box.worker_config, placement=box.placement)
                 for box in self.boxes.values()]
        return self.config.model_copy(update={"boxes": boxes})

    def box_states(self) -> list[dict]:
        """Each box as the overview shows it (:func:`box_state`)."""
        return [box_state(box) for box in self.boxes.values()]

    def summary(self) -> dict:
        """The layout as the overview shows it (no worker configurations)."""
        layout = _layout(self.full_document())
        layout["hold_all"] = self.hold_all
        layout["coupled"] = self.config.coupled
        layout["clock"] = self.settings.worker_clock
        return layout
