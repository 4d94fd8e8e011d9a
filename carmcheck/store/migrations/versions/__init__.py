"""The migrations, one file per schema version (Alembic skips this file)."""
