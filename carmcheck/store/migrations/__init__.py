"""Alembic migrations of the registry (``versions/``): one file per schema version, never edited
once released. :mod:`carmcheck.store.migrate` runs them; see docs/registry.md, "Migrations"."""
