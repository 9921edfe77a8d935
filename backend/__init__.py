"""LBCB Operation Manager backend, on FastAPI: the web server with its REST API and
websockets (``app``, ``api``), the host of the browser dashboard and its viser 3D view
(``viser_view``), the database archive (``db``: SQLite through SQLAlchemy), the link to
the control worker and its telemetry (``runtime``), the services behind the routes
(``services``), the gateway for remote coordinators (``gateway``), the hybrid-simulation
coordinator (``hybrid``) and the ``lbcb-om`` command line (``cli``)."""
