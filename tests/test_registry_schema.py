"""The schema and its migrations: frozen, equal to the tables the queries use on both backends,
and Alembic loaded only when a migration is due."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from registry_fixtures import (  # noqa: E402,F401
    _pg_module_url, _sqlite_template, any_db, pg_schemas, pg_url,
)

from carmcheck.store.registry import MIGRATIONS, SCHEMA_VERSION, Registry  # noqa: E402

# Released migrations are frozen: editing one would leave existing registries behind.
FROZEN_MIGRATIONS = {
    1: "devices, acquisitions, calibrations",
    2: "tolerance studies and routine checks",
    3: "phantom files with calibrations, baseline promotions",
}


def test_released_migrations_are_frozen() -> None:
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    assert dict(MIGRATIONS) == FROZEN_MIGRATIONS
    assert [v for v, _ in MIGRATIONS] == list(range(1, SCHEMA_VERSION + 1))
    cfg = Config()
    cfg.set_main_option("script_location", "carmcheck.store:migrations")
    scripts = list(ScriptDirectory.from_config(cfg).walk_revisions())
    assert {int(s.revision): s.doc for s in scripts} == FROZEN_MIGRATIONS
    assert [s.down_revision for s in reversed(scripts)] == [None, "0001", "0002"]


def test_migrated_database_equals_the_schema_the_queries_use(any_db) -> None:
    """Alembic's autogenerate comparison finds nothing between the migrations and schema.py."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from carmcheck.store.schema import metadata

    with Registry.open(any_db) as reg:
        ctx = MigrationContext.configure(
            reg._conn, opts={"compare_type": True, "compare_server_default": True})
        diff = [d for d in compare_metadata(ctx, metadata)
                if not (d[0] == "remove_table" and d[1].name == "alembic_version")]
        reg._conn.rollback()
    assert diff == []


def _imports(code: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.split()


def test_import_is_light_and_alembic_loads_only_to_migrate(tmp_path: Path) -> None:
    heavy = ("alembic", "psycopg", "numpy", "typer", "rich", "platformdirs", "scipy", "cv2")
    assert _imports(f"import sys, carmcheck.store.registry; print(*(m for m in {heavy!r} "
                    "if m in sys.modules))") == []
    db = tmp_path / "r.sqlite"
    probe = ("import sys; from carmcheck.store.registry import Registry; "
             f"Registry.open({str(db)!r}).close(); "
             "print(*(m for m in ('alembic', 'psycopg') if m in sys.modules))")
    assert _imports(probe) == ["alembic"]  # a new registry: migrated
    assert _imports(probe) == []  # up to date: Alembic is not even imported
