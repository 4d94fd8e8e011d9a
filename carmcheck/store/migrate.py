"""The schema version of a registry, and bringing it up to date with Alembic.

The version is ``max(version)`` of ``schema_migrations``, the registry's own record of every
migration (version, applied_at, description), read with one query and no Alembic: a registry
that is up to date never imports Alembic (about 0.4 s of start-up). Alembic's ``alembic_version``
table sits beside it; a registry made by carmcheck 0.1.0 (schema 1 or 2 written as plain SQL) has
no ``alembic_version`` and is stamped at its version before it is upgraded. Every migration runs
inside the caller's write transaction and is recorded in ``schema_migrations`` by
:func:`record_step`; SQLite also mirrors the version in ``PRAGMA user_version``.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from carmcheck.errors import RegistryError

__all__ = ["MIGRATIONS", "SCHEMA_VERSION", "table_names", "read_version", "upgrade",
           "record_step"]

#: (version, description) of every migration, oldest first (carmcheck/store/migrations/versions)
MIGRATIONS: tuple[tuple[int, str], ...] = (
    (1, "devices, acquisitions, calibrations"),
    (2, "tolerance studies and routine checks"),
    (3, "phantom files with calibrations, baseline promotions"),
)
SCHEMA_VERSION = MIGRATIONS[-1][0]
_STAMP_KEY = "carmcheck_migration_stamp"

_TABLES_SQL = {
    "sqlite": "SELECT name FROM sqlite_master WHERE type = 'table'",
    "postgresql": (
        "SELECT table_name FROM information_schema.tables "
        "WHERE table_schema = current_schema() AND table_type = 'BASE TABLE'"
    ),
}


def table_names(conn: Any) -> set[str]:
    """The tables of the registry's database (SQLite) or current schema (PostgreSQL)."""
    rows = conn.exec_driver_sql(_TABLES_SQL[conn.dialect.name]).all()
    return {r[0] for r in rows if not r[0].startswith("sqlite_")}


def read_version(conn: Any, display: str) -> int:
    """The schema version (0: an empty database).

    Raises
    ------
    RegistryError
        The database holds tables but no ``schema_migrations``: not a carmcheck registry.
    """
    names = table_names(conn)
    if "schema_migrations" in names:
        return int(conn.exec_driver_sql("SELECT max(version) FROM schema_migrations").scalar()
                   or 0)
    if names:
        kind = "an SQLite database" if conn.dialect.name == "sqlite" else "a PostgreSQL database"
        hint = "point --db at a carmcheck registry or a new file"
        if conn.dialect.name == "postgresql":
            hint = ("point --db at a carmcheck registry, an empty database, or an empty schema "
                    "(...?options=-csearch_path%3Dcarmcheck)")
        raise RegistryError(
            f"{display} is {kind} but not a carmcheck registry "
            f"(tables: {', '.join(sorted(names)[:5])})",
            hint=hint,
        )
    return 0


def _config(conn: Any):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", "carmcheck.store:migrations")
    cfg.attributes["connection"] = conn
    return cfg


def upgrade(conn: Any, *, version: int, stamp: datetime) -> None:
    """Apply every migration after ``version`` on ``conn`` (inside its open transaction)."""
    from alembic import command

    cfg = _config(conn)
    conn.info[_STAMP_KEY] = stamp
    try:
        if version and "alembic_version" not in table_names(conn):
            command.stamp(cfg, f"{version:04d}")  # a registry of carmcheck 0.1.0
        command.upgrade(cfg, "head")
    finally:
        conn.info.pop(_STAMP_KEY, None)
    if conn.dialect.name == "sqlite":
        conn.exec_driver_sql(f"PRAGMA user_version = {SCHEMA_VERSION}")


def record_step(*, ctx: Any, step: Any, heads: Any, run_args: Any) -> None:
    """Alembic's ``on_version_apply``: one ``schema_migrations`` row per migration applied."""
    if step.is_stamp or not step.is_upgrade:
        return
    from carmcheck.store.schema import schema_migrations

    conn = ctx.connection
    revision = step.up_revision
    conn.execute(schema_migrations.insert().values(
        version=int(revision.revision), applied_at=conn.info[_STAMP_KEY],
        description=revision.doc.strip(),
    ))
