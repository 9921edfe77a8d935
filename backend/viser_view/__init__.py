"""The live 3D view (issue 11): the rig drawn by viser, behind the backend's login.

``service`` runs the viser server on 127.0.0.1 and moves the scene from the
telemetry; ``scene`` builds and moves the nodes; ``placement``, ``colours`` and
``specimen_shape`` compute where they go and how they look; ``routes`` serves
viser's client at ``/viser/`` and relays its websocket ``/viser``, both for a
logged-in session only.
"""
