"""pytest fixtures of the registry tests: a registry on either backend.

``any_db`` is an empty registry at the current schema, once as a SQLite file and once as a
PostgreSQL schema on the server of ``CARMCHECK_TEST_POSTGRES`` (tests/registry_helpers.py).
Without that variable the PostgreSQL cases are not generated (:data:`BACKENDS` is SQLite alone)
and tests/test_registry_postgres.py, skipped as a whole, says in one line how to run them. A
module's PostgreSQL cases share one schema, emptied before each test (``pg_url``);
``pg_schemas.fresh()`` gives a test its own.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from registry_helpers import PG_ENV, PgSchemas, postgres_base_url  # noqa: E402

#: the backends every registry test runs on
BACKENDS = ["sqlite", "postgresql"] if os.environ.get(PG_ENV, "").strip() else ["sqlite"]


@pytest.fixture(scope="module")
def pg_schemas(request):
    """The test module's schemas on the shared server (dropped at the end of the module)."""
    schemas = PgSchemas(postgres_base_url(), request.module.__name__.rsplit(".", 1)[-1])
    yield schemas
    schemas.close()


@pytest.fixture(scope="module")
def _pg_module_url(pg_schemas) -> str:
    return pg_schemas.fresh()


@pytest.fixture
def pg_url(pg_schemas, _pg_module_url) -> str:
    """The module's registry schema, emptied of records for this test."""
    return pg_schemas.reset(_pg_module_url)


@pytest.fixture(scope="module")
def _sqlite_template(tmp_path_factory) -> Path:
    """An empty registry at the current schema, made once per module (creating and migrating
    one costs about as much as a small test)."""
    from carmcheck.store.registry import Registry

    path = tmp_path_factory.mktemp("template") / "registry.sqlite"
    Registry.open(path).close()
    return path


@pytest.fixture(params=BACKENDS)
def any_db(request, tmp_path):
    """An empty registry at the current schema: a SQLite file path (a copy of the module's
    template), or a PostgreSQL URL (the module's schema, emptied)."""
    if request.param == "sqlite":
        import shutil

        path = tmp_path / "reg" / "registry.sqlite"
        path.parent.mkdir()
        shutil.copy2(request.getfixturevalue("_sqlite_template"), path)
        return path
    return request.getfixturevalue("pg_url")
