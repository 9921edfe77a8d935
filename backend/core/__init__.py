"""Settings and security primitives of the backend."""
