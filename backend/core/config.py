"""Backend settings: one pydantic-settings object, built by ``lbcb-om serve`` (never at import)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from backend.db.models import LONE_STATION, STATION_NAME_LENGTH


class Settings(BaseSettings):
    """Where the backend listens, keeps its data, and how it runs the worker.

    Environment variables use the prefix ``LBCB_OM_`` (``LBCB_OM_ADMIN_PASSWORD``
    sets the first admin's password).
    """

    model_config = SettingsConfigDict(env_prefix="LBCB_OM_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    data_dir: Path = Path("lbcb-om-data")
    database: str | None = Field(None, description="the database's URL (postgresql+psycopg://user@host/db for "
                                                   "a lab's shared database); none: SQLite in the data folder")
    station_name: str = Field(LONE_STATION, min_length=1, max_length=STATION_NAME_LENGTH,
                              pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                              description="this station's name in a lab's shared database, stored with "
                                          "what it writes (runs, events, ...); a database of its own "
                                          f"needs none ({LONE_STATION!r})")
    viser_port: int = Field(0, ge=0, le=65535, description="the 3D view's port on 127.0.0.1, internal "
                                                            "(proxied at /viser); 0: any free one")
    gateway_port: int = Field(6347, ge=1, le=65535)
    openfresco_port: int = Field(8090, ge=1, le=65535)
    admin_password: str | None = None
    worker_clock: str = Field("realtime", pattern="^(realtime|virtual)$")
    worker_rate_hz: float = Field(1000.0, gt=0, le=10_000)
    heartbeat_period_s: float = Field(0.5, gt=0, le=5)
    archive_rate_hz: float = Field(100.0, gt=0, le=1000)
    telemetry_rate_hz: float = Field(20.0, gt=0, le=100)
    session_hours: float = Field(12.0, gt=0, description="a session's lifetime from the login, h")
    session_idle_minutes: float = Field(30.0, gt=0, description="a session unused this long ends, min")
    session_purge_interval_s: float = Field(3600.0, gt=0, description="how often ended sessions are deleted, s")
    control_request_timeout_s: float = Field(30.0, gt=0, le=600,
                                             description="a request for control lapses unanswered after this, s")
    control_socket_watchdog_s: float = Field(20.0, gt=0, le=3600,
                                             description="the holder's pages all closed this long: control is "
                                                         "released and the box holds, s")
    low_disk_free_bytes: int = Field(2**30, ge=0, description="less free space in the data folder warns, B")
    low_disk_free_fraction: float = Field(0.05, ge=0, lt=1,
                                          description="a smaller free fraction of its disk warns too")
    allowed_origins: list[str] = Field(default_factory=list,
                                       description="origins trusted besides the server's own (websockets "
                                                   "and state-changing requests)")

    @property
    def database_path(self) -> Path:
        return (self.data_dir / "lbcb-om.sqlite3").resolve()

    @property
    def database_url(self) -> str:
        """``database``, else the SQLite file in the data folder."""
        return self.database or f"sqlite:///{self.database_path}"

    @property
    def uses_sqlite(self) -> bool:
        """Whether the database is the data folder's SQLite file (checked, WAL, mode 0600)."""
        return self.database is None or self.database.startswith("sqlite")

    @property
    def socket_path(self) -> str:
        # Unix socket paths are limited to 107 bytes: keep it short and per data dir.
        import hashlib
        digest = hashlib.sha1(str(self.data_dir.resolve()).encode()).hexdigest()[:10]
        return f"/tmp/lbcb-om-{digest}.sock"

    @property
    def shm_name(self) -> str:
        return "lbcb-om-" + Path(self.socket_path).stem.removeprefix("lbcb-om-")

    @property
    def journal_dir(self) -> Path:
        return self.data_dir / "journal"

    @property
    def worker_config_path(self) -> Path:
        return self.data_dir / "worker-config.json"
