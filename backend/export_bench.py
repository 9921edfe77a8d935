"""The ``export`` benchmark for ``lbcb-om bench``: an hour of the continuous archive exported.

A run holding an hour of the archive's default signals (the worker's
``DEFAULT_RING_SIGNALS``: time, phase and five signals of six values, 32 columns) at
1 kHz, 3.6 M rows in 3600 one-second chunks appended as the archive appends them
(:func:`backend.runtime.archive.chunk_columns`, :func:`backend.services.samples.append_chunk`,
float32, byte-shuffled and compressed), is exported to ``.mat`` and ``.h5`` by a
process of its own, which reports:

- ``mat_wall_s``, ``h5_wall_s``: each export's time; ``wall_s`` both together;
- ``samples``: the rows in each file; ``mat_bytes``, ``h5_bytes``: their sizes;
- ``peak_rss_mb``: the exporting process's peak resident memory, and
  ``rss_growth_mb`` above what it held before the first export (the data itself is
  3.6 M × 32 × 8 B = 922 MB as float64).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from backend.runtime.archive import chunk_columns
from backend.services import runs, samples, users
from control_worker.worker.shared_state import DEFAULT_RING_SIGNALS

HOUR_S = 3600
RATE_HZ = 1000
BENCH_PASSWORD = "bench-admin-password"

_EXPORT_SCRIPT = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    from backend.db.session import make_engine, make_sessionmaker
    from backend.services.export import export_file

    # From /proc, this process's own: getrusage's ru_maxrss also counts what the parent had
    # resident when it forked this process (Linux keeps the larger across exec), which in a
    # test process that had run many tests was 600 MB before a byte was exported.
    def status_mb(field):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024

    def rss_mb():
        return status_mb("VmRSS")
    url, run_id, folder = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    session = make_sessionmaker(make_engine(url))()
    figures = {"rss_before_mb": rss_mb()}
    for fmt in ("mat", "h5"):
        summary = export_file(session, run_id, fmt, folder / f"hour.{fmt}")
        figures[fmt] = {"wall_s": summary.seconds, "bytes": summary.bytes, "samples": summary.samples}
    figures["peak_rss_mb"] = status_mb("VmHWM")
    print(json.dumps(figures))
""")


def make_hour_run(path: Path, seconds: int = HOUR_S, rate_hz: int = RATE_HZ) -> tuple[str, int]:
    """A new SQLite database at ``path`` with one run of ``seconds`` of the default archive
    signals at ``rate_hz``, one chunk a second; its URL and the run's id."""
    url = f"sqlite:///{path}"
    upgrade_to_head(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            users.ensure_first_admin(session, BENCH_PASSWORD)
            admin = users.get_by_username(session, "admin")
            run = runs.start_run(session, admin, {}, specimen_name="an hour of the archive")
            phase = np.full(rate_hz, 4.0)
            gains = np.arange(1, 7)
            for second in range(seconds):
                time = second + np.arange(rate_hz) / rate_hz
                wave = np.sin(2 * np.pi * 0.5 * time[:, None] * gains)
                ring = {"time": time, "phase": phase, "stroke": 1e-3 * wave, "force": 1e3 * wave,
                        "actuator_command": 1e-3 * wave, "measured_displacement": 1e-3 * wave,
                        "measured_load": 1e3 * wave}
                names, rows = chunk_columns(ring, DEFAULT_RING_SIGNALS, slice(None))
                samples.append_chunk(session, run.id, float(rows[0, 0]), float(rows[-1, 0]), names, rows)
            return url, run.id
    finally:
        engine.dispose()


def measure_export(url: str, run_id: int, folder: Path) -> dict:
    """Export run ``run_id`` of ``url`` to ``folder``/hour.mat and hour.h5 in a new process; its
    figures (``rss_before_mb``, ``peak_rss_mb``, and per format ``wall_s``, ``bytes``, ``samples``)."""
    package_root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", _EXPORT_SCRIPT, url, str(run_id), str(folder)],
                          capture_output=True, text=True, timeout=900, cwd=package_root)
    if done.returncode != 0:
        raise RuntimeError(f"the export process failed: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout)


def export() -> dict:
    """The figures in the module docstring."""
    folder = Path(tempfile.mkdtemp(prefix="lbcb-bench-export-"))
    try:
        url, run_id = make_hour_run(folder / "hour.sqlite3")
        figures = measure_export(url, run_id, folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return {"wall_s": round(figures["mat"]["wall_s"] + figures["h5"]["wall_s"], 2),
            "mat_wall_s": round(figures["mat"]["wall_s"], 2), "h5_wall_s": round(figures["h5"]["wall_s"], 2),
            "samples": figures["mat"]["samples"], "mat_bytes": figures["mat"]["bytes"],
            "h5_bytes": figures["h5"]["bytes"], "peak_rss_mb": round(figures["peak_rss_mb"], 1),
            "rss_growth_mb": round(figures["peak_rss_mb"] - figures["rss_before_mb"], 1)}
