"""Export and import: the whole record as JSON lines, so that a site can change backends.

The file is UTF-8 JSON lines: a header (``{"carmcheck_registry_export": 1, "schema_version": ...,
"tables": [...]}``), one line per row (``{"table": "calibrations", "row": {...}}``) in an order
that satisfies every foreign key, and an end line with the number of rows of each table (a
truncated file is refused). Every column is exported as it is stored: ids (so that links hold),
JSON columns as their very text, time stamps as ISO 8601 UTC with microseconds. Importing into
an empty registry and exporting again gives the same lines (tests/test_registry_exchange.py: SQLite
-> PostgreSQL -> SQLite).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from datetime import datetime
from typing import Any, TextIO

import sqlalchemy as sa

from carmcheck.errors import RegistryError
from carmcheck.store.migrate import SCHEMA_VERSION
from carmcheck.store.privacy import assert_no_patient_keys
from carmcheck.store.schema import DATA_TABLES, JSON_COLUMNS, UtcTimestamp, metadata
from carmcheck.store.values import carmcheck_version, utc_text

FORMAT_KEY = "carmcheck_registry_export"
FORMAT_VERSION = 1
_BATCH = 500


def _plain(value: Any) -> Any:
    return utc_text(value) if isinstance(value, datetime) else value


class ExchangeAPI:
    """(mixed into :class:`~carmcheck.store.registry.Registry`)"""

    def export_records(self, out: TextIO) -> dict[str, int]:
        """Write every record to ``out`` as JSON lines (one consistent snapshot).

        Returns
        -------
        dict
            Rows written per table.
        """
        counts: dict[str, int] = {}
        with self._snapshot():
            tables = [t for t in DATA_TABLES if self._has(t.name)]
            out.write(json.dumps({
                FORMAT_KEY: FORMAT_VERSION, "schema_version": self._version,
                "carmcheck_version": carmcheck_version(), "exported_at": utc_text(None),
                "tables": [t.name for t in tables],
            }) + "\n")
            for table in tables:
                cols = self._columns(table)
                key = [c for c in table.primary_key.columns]
                n = 0
                for row in self._q(sa.select(*cols).order_by(*key)):
                    out.write(json.dumps({"table": table.name,
                                          "row": {k: _plain(v) for k, v in row.items()}},
                                         ensure_ascii=False, allow_nan=False) + "\n")
                    n += 1
                counts[table.name] = n
            out.write(json.dumps({"end": counts}) + "\n")
        return counts

    def import_records(self, lines: Iterable[str], *, source: str = "<import>") -> dict[str, int]:
        """Load an export into this registry, which must hold no records yet; one transaction.

        Raises
        ------
        RegistryError
            The registry is not empty; the file is not an export, is of a newer schema, is
            truncated, or a line does not fit the schema (named by line number); a payload
            carries a patient identifier. Nothing is imported then.
        """
        counts: dict[str, int] = {}
        pending: dict[str, list[dict]] = {}
        header = end = None
        with self.transaction():
            held = {t: n for t, n in self.counts().items()
                    if n and t in {x.name for x in DATA_TABLES}}
            if held:
                shown = ", ".join(f"{n} {t}" for t, n in sorted(held.items()))
                raise RegistryError(
                    f"registry {self.location.display} already holds records ({shown})",
                    hint="import into a new, empty registry",
                )
            for number, line in enumerate(lines, start=1):
                if not line.strip():
                    continue
                where = f"{source} line {number}"
                try:
                    doc = json.loads(line)
                except ValueError as exc:
                    raise RegistryError(
                        f"{where} is not JSON ({exc})",
                        hint="give a file written by 'carmcheck registry export'") from None
                if header is None:
                    header = _check_header(doc, where)
                    continue
                if end is not None:
                    raise RegistryError(f"{where} follows the end line",
                                        hint="the file has been edited")
                if isinstance(doc, dict) and "end" in doc:
                    end = doc["end"]
                    continue
                name, row = _row(doc, where)
                pending.setdefault(name, []).append(row)
                counts[name] = counts.get(name, 0) + 1
                if len(pending[name]) >= _BATCH:
                    self._insert_rows(pending)
            if header is None:
                raise RegistryError(f"{source} is empty",
                                    hint="give a file written by 'carmcheck registry export'")
            self._insert_rows(pending)
            if end is None:
                raise RegistryError(f"{source} has no end line: it is truncated",
                                    hint="export the registry again")
            if {k: v for k, v in end.items() if v} != counts:
                raise RegistryError(
                    f"{source} announces {end} rows but holds {counts}",
                    hint="the file is damaged; export the registry again")
            if not self.location.is_sqlite:
                self._reset_sequences()
        return counts

    def _insert_rows(self, pending: dict[str, list[dict]]) -> None:
        # in the order of DATA_TABLES: the rows a row links to are in before it (an export lists
        # them first, so this holds across batches too)
        for table in DATA_TABLES:
            rows = pending.get(table.name)
            if rows:
                self._x(table.insert(), rows)
                rows.clear()

    def _reset_sequences(self) -> None:
        for table in DATA_TABLES:
            if "id" in table.c and table.c.id.primary_key:
                self._x(sa.text(
                    f"SELECT setval(pg_get_serial_sequence('{table.name}', 'id'), "
                    f"coalesce(max(id), 1), max(id) IS NOT NULL) FROM {table.name}"))


def _check_header(doc: Any, where: str) -> dict:
    if not isinstance(doc, dict) or doc.get(FORMAT_KEY) != FORMAT_VERSION:
        raise RegistryError(f"{where} is not the header of a carmcheck registry export",
                            hint="give a file written by 'carmcheck registry export'")
    version = doc.get("schema_version")
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise RegistryError(
            f"the export has schema version {version}, newer than this carmcheck "
            f"({SCHEMA_VERSION})", hint="upgrade carmcheck")
    return doc


def _row(doc: Any, where: str) -> tuple[str, dict]:
    """A row line checked against the schema: known table and columns, JSON, no patient data."""
    hint = "give a file written by 'carmcheck registry export'"
    if not (isinstance(doc, dict) and isinstance(doc.get("row"), dict)):
        raise RegistryError(f"{where} is not a row", hint=hint)
    name = doc.get("table")
    table = metadata.tables.get(name) if isinstance(name, str) else None
    if table is None or table not in DATA_TABLES:
        raise RegistryError(f"{where} names an unknown table {name!r}", hint=hint)
    row = dict(doc["row"])
    unknown = sorted(set(row) - set(table.c.keys()))
    if unknown:
        raise RegistryError(f"{where}: table {name} has no column {unknown[0]!r}", hint=hint)
    for col in JSON_COLUMNS.get(name, ()):
        text = row.get(col)
        if text is None:
            continue
        if not isinstance(text, str):
            raise RegistryError(f"{where}: {name}.{col} must be JSON text", hint=hint)
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise RegistryError(f"{where}: {name}.{col} is not JSON ({exc})", hint=hint) from None
        assert_no_patient_keys(data, where=f"{name}.{col}")
    for col in table.columns:
        value = row.get(col.name)
        if isinstance(col.type, UtcTimestamp) and value is not None:
            try:
                row[col.name] = datetime.fromisoformat(value)
            except (TypeError, ValueError):
                raise RegistryError(f"{where}: {name}.{col.name} is not an ISO 8601 time",
                                    hint=hint) from None
    return name, row
