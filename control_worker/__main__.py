"""``python -m control_worker``: run one box's control worker.

The only process that commands hardware. It opens no network port: commands
come on a Unix socket, state goes out through shared memory, completed steps
into a durable journal.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import tempfile
from pathlib import Path

from control_worker import compiled
from control_worker.hardware.factory import build_daq
from control_worker.worker import realtime
from control_worker.worker.config import WorkerConfig

#: The interpreter's GIL switch interval in a virtual-clock worker, s (Python's default: 5 ms).
VIRTUAL_SWITCH_INTERVAL_S = 0.0002

def build_parser() -> argparse.ArgumentParser:
    tmp = Path(tempfile.gettempdir())
    parser = argparse.ArgumentParser(prog="python -m control_worker", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="worker configuration JSON (default: the embedded simulated box)")
    parser.add_argument("--socket", default=str(tmp / "lbcb-om-worker.sock"), help="command socket path")
    parser.add_argument("--shm", default="lbcb-om-state", help="shared-memory segment name")
    parser.add_argument("--journal", default=str(tmp / "lbcb-om-journal"), help="step journal directory")
    parser.add_argument("--clock", choices=("realtime", "virtual"), default="realtime")
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default 1000)")
    parser.add_argument("--plant", choices=("process", "inprocess"),
                        help="simulated hardware: the plant in its own process (hydraulics outlive the "
                             "controller) or inside the worker (virtual clock); default: the configuration's "
                             "hardware.plant (auto: own process with the realtime clock)")
    parser.add_argument("--plant-link", help="plant-link segment name (default: <shm>-plant)")
    parser.add_argument("--seconds", type=float, help="stop after this much loop time")
    parser.add_argument("--rt-priority", type=int, default=50,
                        help="SCHED_FIFO priority of the real-time loop, 0 for none (default 50)")
    parser.add_argument("--cpu", type=int, default=-1,
                        help="CPU to pin the real-time loop to, negative from the last (default -1)")
    parser.add_argument("--station", help="the station's shared block: this worker is a box of that station "
                                           "(its clock, its hold word); with --box")
    parser.add_argument("--box", choices=("A", "B", "C"), help="this worker's box in the station (with --station)")
    parser.add_argument("--niceness", type=int, choices=range(-20, 20), metavar="-20..19",
                        help="the niceness to run at (the backend passes the one it was started at: it "
                             "raised its own, which the worker would otherwise inherit)")
    return parser


def apply_niceness(niceness: int | None) -> None:
    """Run at ``niceness`` (None: as inherited); a refusal is logged and changes nothing."""
    if niceness is None:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, 0, niceness)
    except OSError as exc:
        logging.warning("niceness %d refused (%s): running at %d", niceness, exc, os.getpriority(os.PRIO_PROCESS, 0))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.station is None) != (args.box is None):
        parser.error("--station and --box go together")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker %(levelname)s %(message)s")
    apply_niceness(args.niceness)           # before any thread starts: they inherit it
    from control_worker.worker.service import Worker

    # SIGTERM before the loop runs (during start-up) must still end in a clean close.
    stop_requested = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop_requested.update(now=True))
    try:
        config = WorkerConfig.load(args.config)
        daq = build_daq(config.hardware, args.rate, clock=args.clock, plant=args.plant,
                        link=args.plant_link or f"{args.shm}-plant", config_path=args.config)
        station = None if args.station is None else (args.station, args.box)
        worker = Worker(config, args.socket, args.shm, Path(args.journal), args.clock, args.rate, daq, station)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"control_worker: error: {exc}", file=sys.stderr)
        return 2

    def stop(signum, frame):
        worker.running = False

    worker.running = not stop_requested["now"]       # before the handler: no SIGTERM is lost
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    if args.clock == "realtime":
        logging.info("loop scheduling: %s", realtime.apply(args.rt_priority, args.cpu))
        # The channel's threads (the e-stop's path) just below the loop: they preempt
        # everything of normal priority but never the loop itself.
        worker.channel.thread_priority = max(0, args.rt_priority - 5)
    else:
        # On the virtual clock the loop runs flat out while a step moves: the channel's
        # threads (a reply, the next command) would wait up to the interpreter's 5 ms
        # switch interval for the GIL (a step's acceptance took ~3 ms to reach the backend).
        sys.setswitchinterval(VIRTUAL_SWITCH_INTERVAL_S)
    logging.info("per-tick kernels: %s", compiled.describe())
    try:
        worker.run(args.seconds)
    finally:
        worker.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
