"""The control worker process: loop, shared memory, command channel, journal."""
