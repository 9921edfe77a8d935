"""Run ``lbcb-om`` in a child process with stderr on a pseudo-terminal, as a user's shell would.

stdout stays a pipe (what a script reads); stderr is the pty's slave end, 200
columns wide, so the command sees a terminal there and draws its progress bar.
``interrupt_when(stderr so far)`` sends SIGINT once it says so (Ctrl-C), once.
"""

from __future__ import annotations

import fcntl
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COLUMNS = 200
# What would make rich decide for itself whether it draws (or strip its colours): left out.
_RICH_SETTINGS = ("FORCE_COLOR", "NO_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "TERM", "COLUMNS", "LINES")


@dataclass
class Finished:
    returncode: int
    stdout: str
    stderr: str          # every byte the terminal got, escape sequences included
    interrupted: bool    # SIGINT was sent


def environment() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _RICH_SETTINGS}
    return {**env, "TERM": "xterm-256color", "COLUMNS": str(COLUMNS), "PYTHONUNBUFFERED": "1"}


def run_cli(argv: list[str], *, terminal: bool = True, interrupt_when=None, timeout_s: float = 60.0) -> Finished:
    """``python -m backend.cli ARGV``; stderr on a pty if ``terminal``, else a pipe."""
    command = [sys.executable, "-m", "backend.cli", *argv]
    if not terminal:
        done = subprocess.run(command, cwd=ROOT, env=environment(), stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=timeout_s)
        return Finished(done.returncode, done.stdout, done.stderr, False)
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, COLUMNS, 0, 0))
    child = subprocess.Popen(command, cwd=ROOT, env=environment(), stdin=subprocess.DEVNULL,
                             stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    out: list[bytes] = []
    reader = threading.Thread(target=lambda: out.append(child.stdout.read()), daemon=True)
    reader.start()
    err, sent, deadline = b"", False, time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.05)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:            # the child closed the terminal
                    chunk = b""
                if not chunk:
                    break
                err += chunk
                if interrupt_when is not None and not sent and interrupt_when(err.decode(errors="replace")):
                    child.send_signal(signal.SIGINT)
                    sent = True
            elif child.poll() is not None:
                break
        else:
            raise TimeoutError(f"lbcb-om {' '.join(argv)} ran past {timeout_s} s")
        child.wait(timeout=timeout_s)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        os.close(master)
    reader.join(timeout_s)
    return Finished(child.returncode, b"".join(out).decode(), err.decode(errors="replace"), sent)
