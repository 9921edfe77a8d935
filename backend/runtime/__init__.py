"""What the backend runs beside its routes: the worker supervisor, the bridge, telemetry."""
