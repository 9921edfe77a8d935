"""The live 3D view: the rig drawn by viser, behind the backend's login.

``service`` runs the viser server on 127.0.0.1 and moves the scene from the
telemetry; ``gate`` lets only the backend's relays into viser's port;
``scene`` builds and moves the nodes, shared ones and each viewer's own;
``station_scene`` does it for a station of several boxes (each at its placement,
the specimen between them);
``client_display`` gives each viewer its own display controls; ``placement``,
``colours`` and ``specimen_shape`` compute where the nodes go and how they look;
``routes`` serves viser's client at ``/viser/`` and relays its websocket
``/viser``, both for a logged-in session only, passing on from the browser only
what ``message_filter`` lets through, at the rates ``rate_cap`` holds.
"""
