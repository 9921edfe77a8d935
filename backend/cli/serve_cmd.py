"""``lbcb-om serve``: the operation manager (backend, worker, simulated box) on localhost."""

from __future__ import annotations

from pathlib import Path


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve", help="run the backend, the control worker and the simulated box",
        description="Start the FastAPI backend on 127.0.0.1, supervising the control worker and the "
                    "simulated 1/5th-scale box with the RC pier. The first admin's password comes from "
                    "LBCB_OM_ADMIN_PASSWORD or is printed once on first start.")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--data-dir", type=Path, default=Path("lbcb-om-data"))
    parser.add_argument("--viser-port", type=int, default=8080)
    parser.add_argument("--gateway-port", type=int, default=6347)
    parser.add_argument("--openfresco-port", type=int, default=8090)
    parser.add_argument("--clock", choices=("realtime", "virtual"), default="realtime",
                        help="the worker's clock (default realtime, with the plant in its own process)")
    parser.set_defaults(run=run)


def run(args) -> int:
    """Serve until stopped; 2 (and what to do, on stderr) when the database is damaged."""
    import sys

    import uvicorn

    from backend.app import create_app
    from backend.core.config import Settings
    from backend.db.session import DatabaseDamaged, check_database

    settings = Settings(host=args.host, port=args.port, data_dir=args.data_dir, viser_port=args.viser_port,
                        gateway_port=args.gateway_port, openfresco_port=args.openfresco_port,
                        worker_clock=args.clock)
    try:
        check_database(settings.database_path)     # the lifespan checks again; this says it without a traceback
    except DatabaseDamaged as exc:
        print(f"lbcb-om serve: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"LBCB Operation Manager on http://{settings.host}:{settings.port} "
          f"(API docs at /docs), data in {settings.data_dir.resolve()}", flush=True)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")
    return 0
