"""A run's ``.mat`` or ``.h5`` export as a download: written to a temporary file, then streamed.

The route is synchronous, so FastAPI runs it on a worker thread: the export (a long
run's takes seconds) never holds the event loop. The file is written in a temporary
folder of the data folder (not ``/tmp``, often a small RAM disk), streamed by a
``FileResponse`` and deleted by its background task once sent, or if sending fails.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from fastapi import Request
from fastapi.responses import FileResponse
from sqlalchemy.orm import Session
from starlette.background import BackgroundTask

from backend.services import export

EXPORTS_FOLDER_PREFIX = ".export-"


def export_response(request: Request, session: Session, run_id: int, fmt: str, hybrid: bool = False) -> FileResponse:
    """Run ``run_id`` (a hybrid run's, ``hybrid``) exported as ``fmt``, as an attachment
    named ``run-<id>.<fmt>`` (``hybrid-run-<id>.<fmt>``).

    Raises
    ------
    RunNotFound, HybridRunNotFound, ExportError, MatSizeError
        Nothing is left on disk.
    """
    data_dir = Path(request.app.state.settings.data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(dir=data_dir, prefix=EXPORTS_FOLDER_PREFIX))
    try:
        name = export.file_name(run_id, fmt, hybrid)
        summary = export.export_file(session, run_id, fmt, folder / name, hybrid=hybrid)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return FileResponse(summary.path, media_type=export.MEDIA_TYPES[fmt], filename=name,
                        background=BackgroundTask(shutil.rmtree, folder, ignore_errors=True))
