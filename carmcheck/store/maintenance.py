"""What ``carmcheck registry info`` and ``verify`` report: counts, versions, invariants."""

from __future__ import annotations

import json
from typing import Any

import sqlalchemy as sa

from carmcheck.store.migrate import SCHEMA_VERSION, table_names
from carmcheck.store.privacy import PatientDataError, assert_no_patient_keys
from carmcheck.store.schema import JSON_COLUMNS, metadata
from carmcheck.store.schema import baseline_promotions as pro_t
from carmcheck.store.schema import calibration_acquisitions as cal_acq_t
from carmcheck.store.schema import calibrations as cal_t


class MaintenanceAPI:
    """(mixed into :class:`~carmcheck.store.registry.Registry`)"""

    def counts(self) -> dict[str, int]:
        """Row count of every table (for tests, diagnostics and backups), by name."""
        with self._reading():
            names = sorted(table_names(self._conn))
            return {n: int(self._q(f'SELECT count(*) AS n FROM "{n}"')[0]["n"]) for n in names}

    def info(self) -> dict[str, Any]:
        """Backend, where, schema version (and this carmcheck's), migrations and row counts."""
        out: dict[str, Any] = {
            "backend": self.backend,
            "registry": self.location.display,
            "schema_version": self.schema_version(),
            "carmcheck_schema_version": SCHEMA_VERSION,
            "readonly": self.readonly,
            "migrations": [{"version": v, "applied_at": at, "description": d}
                           for v, at, d in self.migrations()],
            "counts": self.counts(),
        }
        if self.location.is_sqlite:
            path = self.location.path
            out["journal_mode"] = self._q("PRAGMA journal_mode")[0]["journal_mode"]
            out["size_bytes"] = sum(p.stat().st_size for p in
                                    (path, path.with_name(path.name + "-wal")) if p.exists())
        else:
            out["server_version"] = self._q("SHOW server_version")[0]["server_version"]
        return out

    def verify(self) -> list[str]:
        """Check the database and the records' invariants; returns the problems (empty = sound).

        SQLite's ``integrity_check`` and ``foreign_key_check`` (PostgreSQL enforces foreign keys
        itself); every table and column of this schema present; ``alembic_version`` agreeing
        with ``schema_migrations``; every calibration linked to at least one acquisition; every
        promotion naming a calibration of its own serial and view; every JSON column valid JSON
        with no patient-identifier key.
        """
        with self._reading():
            problems: list[str] = []
            if self.location.is_sqlite:
                problems += [f"integrity_check: {r['integrity_check']}"
                             for r in self._q("PRAGMA integrity_check")
                             if r["integrity_check"] != "ok"]
                problems += [f"foreign_key_check: {r['table']} row {r['rowid']} -> {r['parent']}"
                             for r in self._q("PRAGMA foreign_key_check")]
            problems += self._schema_problems()
            if problems:
                return problems
            problems += [f"calibration {r['id']} has no acquisitions" for r in self._q(
                sa.select(cal_t.c.id).where(cal_t.c.id.not_in(
                    sa.select(cal_acq_t.c.calibration_id))))]
            if self._has(pro_t.name):
                mismatched = (sa.select(pro_t.c.id, pro_t.c.calibration_id)
                              .join(cal_t, cal_t.c.id == pro_t.c.calibration_id)
                              .where(sa.or_(cal_t.c.serial != pro_t.c.serial,
                                            cal_t.c.view != pro_t.c.view)))
                problems += [f"promotion {r['id']} names calibration {r['calibration_id']} of "
                             "another serial or view" for r in self._q(mismatched)]
            problems += self._payload_problems()
            return problems

    def _schema_problems(self) -> list[str]:
        """Tables and columns the schema version as opened should have (an older one read as
        it is lacks what later versions added, rightly)."""
        names = table_names(self._conn)
        expected = [t for t in metadata.sorted_tables if self._has(t.name)]
        problems = [f"table {t.name} is missing" for t in expected if t.name not in names]
        inspector = sa.inspect(self._conn)
        for t in expected:
            if t.name in names:
                have = {c["name"] for c in inspector.get_columns(t.name)}
                problems += [f"column {t.name}.{c.name} is missing" for c in self._columns(t)
                             if c.name not in have]
        if "alembic_version" in names:
            revs = [r["version_num"] for r in self._q("SELECT version_num FROM alembic_version")]
            if revs != [f"{self._version:04d}"]:
                problems.append(f"alembic_version {revs} disagrees with schema_migrations "
                                f"(version {self._version})")
        elif self._version > 2:  # carmcheck 0.1.0 wrote versions 1 and 2 without Alembic
            problems.append("alembic_version is missing")
        return problems

    def _payload_problems(self) -> list[str]:
        problems = []
        for name, cols in JSON_COLUMNS.items():
            if not self._has(name):
                continue
            table = metadata.tables[name]
            for row in self._q(sa.select(table.c.id, *(table.c[c] for c in cols))):
                for col in cols:
                    text = row[col]
                    if text is None:
                        continue
                    try:
                        assert_no_patient_keys(json.loads(text), where=f"{name}.{col}")
                    except ValueError as exc:
                        problems.append(f"{name} {row['id']}: {col} is not JSON ({exc})")
                    except PatientDataError as exc:
                        problems.append(f"{name} {row['id']}: {exc.message}")
        return problems
