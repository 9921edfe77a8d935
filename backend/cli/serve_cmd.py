"""``lbcb-om serve``: the operation manager (backend, worker, simulated box).

On 127.0.0.1 by default. For remote tele-monitoring: TLS in the server
(``--tls-cert``/``--tls-key``: HTTPS and WSS on the one port), or a reverse
proxy in front (``--trusted-proxy``, ``--root-path``); see ``docs/deployment.md``.
Every connection's request headers are due within a few seconds, and one address
may hold only so many connections (:mod:`backend.api.connection_limits`).
"""

from __future__ import annotations

from pathlib import Path


def _port(text: str) -> int:
    """A TCP port number, 1-65535 (argparse reports anything else as a usage error)."""
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port number (1-65535)")
    return port


def _loopback_port(text: str) -> int:
    """A port for a server only the backend talks to: 0-65535, 0 picking a free one."""
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port number (0-65535; 0: any free one)")
    return port


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve", help="run the backend, the control worker and the simulated box",
        description="Start the FastAPI backend on 127.0.0.1, supervising the control worker and the "
                    "simulated 1/5th-scale box with the RC pier. The first admin's password comes from "
                    "LBCB_OM_ADMIN_PASSWORD or is printed once on first start.")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=_port, default=8000)
    parser.add_argument("--data-dir", type=Path, default=Path("lbcb-om-data"))
    parser.add_argument("--viser-port", type=_loopback_port, default=0,
                        help="the 3D view's internal port on 127.0.0.1 (default 0: any free one); browsers "
                             "reach the view through the backend at /viser/, after the login")
    parser.add_argument("--gateway-port", type=_port, default=6347,
                        help="the gateway's text protocol port (LBCB/NTCP: UI-SimCor, OpenFresco ECLabVIEW)")
    parser.add_argument("--openfresco-port", type=_port, default=8090,
                        help="the gateway's binary protocol port (OpenSees genericClient, OpenFresco ECGenericTCP)")
    parser.add_argument("--gateway-host", default="127.0.0.1",
                        help="the address the gateway listens on (default loopback; clients are also checked "
                             "against its allow-list)")
    parser.add_argument("--gateway-allow", action="append", default=None, metavar="CIDR",
                        help="client networks the gateway accepts (repeatable; default loopback only); an "
                             "API key for open-session comes from LBCB_OM_GATEWAY_API_KEY")
    parser.add_argument("--openfresco-map", type=Path, default=None,
                        help="JSON file mapping the binary protocol's element DOFs to the control point")
    parser.add_argument("--remote-control", action="store_true",
                        help="remote control enabled from the start (unattended test rigs); otherwise an "
                             "operator enables it from the dashboard or POST /api/gateway/remote-control")
    parser.add_argument("--no-gateway", action="store_true", help="start no gateway process")
    parser.add_argument("--clock", choices=("realtime", "virtual"), default="realtime",
                        help="the worker's clock (default realtime, with the plant in its own process)")
    parser.add_argument("--station", type=Path, default=None, metavar="FILE",
                        help="a station document (1-3 boxes, their placements, a shared specimen: "
                             "docs/station.md) installed in the data folder before the start; without it "
                             "the data folder's station runs (by default one simulated box)")
    lab = parser.add_argument_group("a lab's shared database (docs/deployment.md)")
    lab.add_argument("--database-url", default=None, metavar="URL",
                     help="the lab's PostgreSQL, postgresql+psycopg://role:password@host/database (or "
                          "LBCB_OM_DATABASE); migrated once by `lbcb-om db upgrade`; default: SQLite in the "
                          "data folder")
    lab.add_argument("--station-name", default=None, metavar="NAME",
                     help="this station's name in the shared database (letters, digits, . _ -), stored with "
                          "its runs; required with --database-url (or LBCB_OM_STATION_NAME)")
    remote = parser.add_argument_group("remote access (docs/deployment.md)")
    remote.add_argument("--tls-cert", type=Path, default=None, metavar="FILE",
                        help="the server certificate (PEM, with its chain): HTTPS and WSS on --port")
    remote.add_argument("--tls-key", type=Path, default=None, metavar="FILE",
                        help="the certificate's private key (PEM)")
    remote.add_argument("--insecure-http", action="store_true",
                        help="allow plain HTTP on an address that is not loopback (passwords and session "
                             "tokens then cross the network in clear text)")
    remote.add_argument("--trusted-proxy", action="append", default=None, metavar="ADDRESS",
                        help="a reverse proxy's address (IP or CIDR, repeatable) whose X-Forwarded-For and "
                             "X-Forwarded-Proto are believed; from anyone else they are ignored")
    remote.add_argument("--root-path", type=_root_path, default="",
                        help="the sub-path the reverse proxy serves the app under, e.g. /lbcb (the proxy "
                             "strips it before forwarding)")
    parser.set_defaults(run=run)


def _root_path(text: str) -> str:
    """A sub-path such as ``/lbcb``: a leading ``/``, no trailing one, URL-safe characters only,
    no ``.`` or ``..`` segment."""
    import argparse
    import re

    path = text.rstrip("/")
    if path and not re.fullmatch(r"(/(?!\.+(?:/|$))[A-Za-z0-9._~-]+)+", path):
        raise argparse.ArgumentTypeError(f"{text!r} is not a sub-path like /lbcb")
    return path


def _is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is reachable from this machine only."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def transport_refusal(args) -> str | None:
    """Why these options must not start a server, or None.

    A certificate needs its key and the reverse; a ``--host`` other than loopback
    needs TLS, or ``--insecure-http`` said explicitly.
    """
    if (args.tls_cert is None) != (args.tls_key is None):
        return "--tls-cert and --tls-key go together"
    for option, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
        if path is not None and not path.is_file():
            return f"{option} {path}: no such file"
    if args.tls_cert is None and not args.insecure_http and not _is_loopback(args.host):
        return (f"--host {args.host} is reachable from the network, where passwords and session tokens "
                "must not travel in clear text: give --tls-cert and --tls-key (or serve on 127.0.0.1 "
                "behind a TLS reverse proxy), or --insecure-http to accept that risk")
    return None


def _station_refusal(settings, path: Path | None) -> str | None:
    """Install the station document ``path`` in the data folder (when given), after checking it
    and the data folder's station can run; why not, or None."""
    import json

    from pydantic import ValidationError

    from backend.runtime.station import StationError, check_runnable, install_station, read_station
    from control_worker.station.config import StationConfig

    try:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        if path is not None:
            try:
                station = StationConfig.read(json.loads(path.read_text()))
            except OSError as exc:
                return f"--station {path}: {exc.strerror or exc}"
            except json.JSONDecodeError as exc:
                return f"--station {path}: not JSON ({exc})"
            check_runnable(station, settings.worker_clock)
            install_station(settings, station)
        else:
            check_runnable(read_station(settings), settings.worker_clock)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(part) for part in first["loc"]) or "the document"
        return f"--station {path}: {exc.error_count()} invalid field(s); {where}: {first['msg']}"
    except StationError as exc:
        return f"the station cannot run: {exc}"
    except OSError as exc:
        return f"the data folder {settings.data_dir}: {exc.strerror or exc}"
    return None


def database_refusal(settings) -> str | None:
    """Why the database cannot be started on (what to do, in one message), or None: a damaged
    SQLite file; a PostgreSQL URL that is malformed, unreachable or not at this version's
    schema, or with no station name (stations sharing a database must tell their runs apart).
    The lifespan checks again; this says it without a traceback."""
    from backend.db.models import LONE_STATION
    from backend.db.session import DatabaseDamaged, DatabaseNotReady, check_database, check_postgres, engine_name

    try:
        if settings.uses_sqlite:
            check_database(settings.database_path)
            return None
        if engine_name(settings.database_url) != "postgresql":
            return "the database is SQLite (the default) or PostgreSQL (postgresql+psycopg://...)"
        if settings.station_name == LONE_STATION:
            return ("a shared database needs this station's name: --station-name NAME (each station of the "
                    "lab its own, e.g. fifth-scale-1)")
        check_postgres(settings.database_url)
    except (DatabaseDamaged, DatabaseNotReady, ValueError) as exc:
        return str(exc)
    return None


def run(args) -> int:
    """Serve until stopped; 2 (and what to do, on stderr) when the database cannot be used."""
    import gc
    import sys

    import uvicorn

    from backend.api.body_limit import MAX_BODY_BYTES
    from backend.api.connection_limits import LimitedHttpToolsProtocol
    from backend.app import create_app
    from backend.core import scheduling
    from backend.core.config import Settings
    from pydantic import ValidationError

    from backend.gateway.mapping import load_mapping

    refusal = transport_refusal(args)
    if refusal is not None:
        print(f"lbcb-om serve: {refusal}", file=sys.stderr, flush=True)
        return 2
    if args.openfresco_map is not None and not args.no_gateway:
        load_mapping(args.openfresco_map)          # a bad map is a clear error now, not a gateway that keeps dying
    lab = {key: value for key, value in (("database", args.database_url), ("station_name", args.station_name))
           if value is not None}
    try:
        settings = Settings(host=args.host, port=args.port, data_dir=args.data_dir, viser_port=args.viser_port,
                            gateway_port=args.gateway_port, openfresco_port=args.openfresco_port,
                            worker_clock=args.clock, **lab)
    except ValidationError as exc:
        first = exc.errors()[0]
        flag = {"database": "database-url"}.get(str(first["loc"][0]), str(first["loc"][0]).replace("_", "-"))
        print(f"lbcb-om serve: --{flag}: {first['msg']}", file=sys.stderr, flush=True)
        return 2
    refusal = database_refusal(settings)
    if refusal is not None:
        print(f"lbcb-om serve: {refusal}", file=sys.stderr, flush=True)
        return 2
    refusal = _station_refusal(settings, args.station)
    if refusal is not None:
        print(f"lbcb-om serve: {refusal}", file=sys.stderr, flush=True)
        return 2
    scheme = "https" if args.tls_cert is not None else "http"
    print(f"LBCB Operation Manager on {scheme}://{settings.host}:{settings.port}{args.root_path} "
          f"(API docs at /docs), data in {settings.data_dir.resolve()}", flush=True)
    if not settings.uses_sqlite:
        from sqlalchemy.engine import make_url
        print(f"station {settings.station_name} on the lab's database "
              f"{make_url(settings.database_url).render_as_string(hide_password=True)}", flush=True)
    # Websockets: no per-message compression (it ran on the event loop for every
    # history and was the largest cost under load), the sans-io protocol (fewer
    # steps per frame), and frames capped where the app caps them (64 KiB) so
    # uvicorn never buffers 16 MiB first.
    gateway = None if args.no_gateway else {"host": args.gateway_host, "gateway_port": args.gateway_port,
                                            "openfresco_port": args.openfresco_port,
                                            "openfresco_map": args.openfresco_map, "allow": args.gateway_allow}
    # Before the server starts a thread or a child (they inherit it): a step's path must not
    # queue behind the machine's other work (backend.core.scheduling).
    taken = scheduling.raise_priority(0, scheduling.NICE_RAISE)
    print(f"scheduling: {taken}", flush=True)
    app = create_app(settings, gateway=gateway, remote_control=args.remote_control)
    # Everything imported so far lives as long as the server: out of the collector's
    # sight, so that a full collection under load walks only what requests made
    # (pauses of 100-240 ms were seen under the e-stop bench's flood without it).
    gc.collect()
    gc.freeze()
    # Forwarded headers only from the proxies named (uvicorn would otherwise believe loopback).
    proxies = args.trusted_proxy or []
    # HTTP: uvicorn's httptools protocol with a header timeout and a per-address
    # connection cap (backend.api.connection_limits).
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info", http=LimitedHttpToolsProtocol,
                ws="websockets-sansio", ws_per_message_deflate=False, ws_max_size=MAX_BODY_BYTES + 1024,
                ssl_certfile=args.tls_cert, ssl_keyfile=args.tls_key, root_path=args.root_path,
                proxy_headers=bool(proxies), forwarded_allow_ips=proxies or None)
    return 0
