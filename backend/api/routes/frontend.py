"""The dashboard: ``frontend/`` served at ``/`` (DESIGN §9).

``GET /`` answers ``frontend/index.html`` and ``GET /favicon.svg`` the icon beside
it; ``/js``, ``/css`` and ``/vendor`` are static mounts of those folders (content types from the file names, path
traversal refused by Starlette). Nothing here needs a login: the page holds no
data, and everything it shows comes from ``/api`` and ``/ws`` with the session
cookie. Responses carry ``Cache-Control: no-cache``, so a browser revalidates
(ETag / Last-Modified) and never runs yesterday's scripts against today's API.
The folder is the repository's (an editable install or ``make serve``); a
missing one answers 404 rather than stopping the backend.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

FRONTEND_DIR = Path(__file__).resolve().parents[3] / "frontend"
STATIC_FOLDERS = ("js", "css", "vendor")
CACHE_CONTROL = "no-cache"


class _RevalidatedStaticFiles(StaticFiles):
    """Static files a browser must revalidate before each use."""

    async def check_config(self) -> None:
        """A folder not there (yet) answers 404 for its files instead of 500."""
        if self.directory is not None and Path(self.directory).is_dir():
            await super().check_config()

    def file_response(self, *args, **kwargs):
        response = super().file_response(*args, **kwargs)
        response.headers["cache-control"] = CACHE_CONTROL
        return response


def install(app: FastAPI, frontend_dir: Path = FRONTEND_DIR) -> None:
    """Add ``GET /``, ``GET /favicon.svg`` and the static mounts to ``app`` (after its API routes)."""
    index = frontend_dir / "index.html"
    icon = frontend_dir / "favicon.svg"

    @app.get("/", include_in_schema=False)
    def dashboard():
        if not index.is_file():
            return JSONResponse({"detail": f"no dashboard at {frontend_dir}"}, status_code=404)
        return FileResponse(index, media_type="text/html", headers={"cache-control": CACHE_CONTROL})

    @app.get("/favicon.svg", include_in_schema=False)
    def favicon():
        if not icon.is_file():
            return JSONResponse({"detail": f"no icon at {frontend_dir}"}, status_code=404)
        return FileResponse(icon, media_type="image/svg+xml", headers={"cache-control": CACHE_CONTROL})

    for folder in STATIC_FOLDERS:
        app.mount(f"/{folder}", _RevalidatedStaticFiles(directory=frontend_dir / folder, check_dir=False),
                  name=f"frontend-{folder}")
