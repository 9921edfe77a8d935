"""Storage: the ORM models (``models``), engines and migrations (``session``).

The schema belongs to the Alembic revisions in the top-level ``alembic/``
folder; the application upgrades the database on start
(:func:`backend.db.session.upgrade_to_head`) and never calls ``create_all``.
"""
