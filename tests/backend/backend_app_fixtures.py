"""A backend without a worker (``start_worker=False``): enough for login, health and
start-up tests, and it starts in a fraction of a second."""

from __future__ import annotations

import contextlib
from pathlib import Path

from fastapi.testclient import TestClient

from backend.app import create_app
from backend.core.config import Settings

ADMIN_PASSWORD = "no-worker-admin-password"


def settings_in(data_dir: Path, **overrides) -> Settings:
    return Settings(**{"data_dir": data_dir, "admin_password": ADMIN_PASSWORD, "worker_clock": "virtual",
                       **overrides})


@contextlib.contextmanager
def app_without_worker(data_dir: Path, **overrides):
    """A TestClient around ``create_app(..., start_worker=False)`` with its lifespan running."""
    app = create_app(settings_in(data_dir, **overrides), start_worker=False)
    with TestClient(app) as client:
        yield client
