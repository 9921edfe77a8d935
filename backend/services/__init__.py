"""Storage services: plain functions on a SQLAlchemy :class:`~sqlalchemy.orm.Session`.

One module per job (users, auth, control, audit, configurations, runs, steps,
samples, worker_settings). A function that changes data commits its own transaction, its audit
event included, so a change and its audit record are stored together or not
at all. Errors are exceptions subclassing the built-in that fits (ValueError
for bad input, LookupError for what does not exist, PermissionError for what
a user may not do, RuntimeError for a state that refuses the request).
"""
