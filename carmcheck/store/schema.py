"""The registry's tables at the current schema version, as SQLAlchemy Core (both backends).

This is what the queries use; the migrations in :mod:`carmcheck.store.migrations` build the same
tables step by step and are frozen (tests/test_registry_schema.py checks that a migrated database
and this metadata agree, on SQLite and PostgreSQL). Changing a table means a new migration *and*
the change here.

Types: time stamps are :class:`UtcTimestamp` (ISO 8601 UTC text on SQLite, as carmcheck has
always written them; ``timestamp with time zone`` on PostgreSQL); JSON columns are text holding
compact JSON on both; floats are double precision.
"""

from __future__ import annotations

from datetime import datetime

import sqlalchemy as sa

from carmcheck.store.migrate import SCHEMA_VERSION
from carmcheck.store.values import as_utc, utc_text

__all__ = ["SCHEMA_VERSION", "ADDED_IN", "UtcTimestamp", "metadata", "DATA_TABLES", "JSON_COLUMNS"]

#: what an older schema lacks, for reading it as it is: {version: (tables, {table: columns})}
ADDED_IN = {
    2: (("studies", "study_calibrations", "checks", "check_acquisitions", "check_calibrations"),
        {}),
    3: (("baseline_promotions",), {"calibrations": ("phantom_text", "phantom_format")}),
}


class UtcTimestamp(sa.types.TypeDecorator):
    """An aware UTC datetime: ISO text on SQLite, ``timestamptz`` on PostgreSQL."""

    impl = sa.Text
    cache_ok = True

    def load_dialect_impl(self, dialect):
        if dialect.name == "postgresql":
            return dialect.type_descriptor(sa.DateTime(timezone=True))
        return dialect.type_descriptor(sa.Text())

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if isinstance(value, str):
            value = datetime.fromisoformat(value)
        return as_utc(value) if dialect.name == "postgresql" else utc_text(value)

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        if isinstance(value, str):
            value = datetime.fromisoformat(value)
        return as_utc(value)


metadata = sa.MetaData()


def _fk(target: str, **kw) -> sa.ForeignKey:
    return sa.ForeignKey(target, **kw)


schema_migrations = sa.Table(
    "schema_migrations", metadata,
    sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("applied_at", UtcTimestamp, nullable=False),
    sa.Column("description", sa.Text, nullable=False),
)

devices = sa.Table(
    "devices", metadata,
    sa.Column("serial", sa.Text, primary_key=True),
    sa.Column("manufacturer", sa.Text),
    sa.Column("model", sa.Text),
    sa.Column("first_seen", UtcTimestamp, nullable=False),
    sa.CheckConstraint("length(serial) > 0", name="devices_serial_check"),
)

acquisitions = sa.Table(
    "acquisitions", metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("serial", sa.Text, _fk("devices.serial"), nullable=False),
    sa.Column("path", sa.Text, nullable=False),
    sa.Column("sha256", sa.Text, nullable=False, unique=True),
    sa.Column("view", sa.Text),
    sa.Column("acquired_at", sa.Text),
    sa.Column("pixel_spacing_mm", sa.Float),
    sa.Column("tags", sa.Text, nullable=False, server_default="{}"),
    sa.Column("detections", sa.Text),
    sa.Column("created_at", UtcTimestamp, nullable=False),
    sa.CheckConstraint("length(sha256) = 64", name="acquisitions_sha256_check"),
    sa.CheckConstraint("view IS NULL OR view IN ('AP', 'LAT')", name="acquisitions_view_check"),
    sa.Index("acquisitions_by_serial", "serial", "view"),
)

calibrations = sa.Table(
    "calibrations", metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("serial", sa.Text, _fk("devices.serial"), nullable=False),
    sa.Column("view", sa.Text, nullable=False),
    sa.Column("f_px", sa.Float, nullable=False),
    sa.Column("cx_px", sa.Float, nullable=False),
    sa.Column("cy_px", sa.Float, nullable=False),
    sa.Column("k1", sa.Float),
    sa.Column("k2", sa.Float),
    sa.Column("std_f_px", sa.Float),
    sa.Column("std_cx_px", sa.Float),
    sa.Column("std_cy_px", sa.Float),
    sa.Column("rms_px", sa.Float),
    sa.Column("n_images", sa.Integer, nullable=False),
    sa.Column("pixel_spacing_mm", sa.Float),
    sa.Column("f_mm", sa.Float),
    sa.Column("phantom_name", sa.Text, nullable=False),
    sa.Column("phantom_sha256", sa.Text, nullable=False),
    sa.Column("no_baseline",
              sa.Boolean(create_constraint=True, name="calibrations_no_baseline_check"),
              nullable=False, server_default=sa.false()),
    sa.Column("carmcheck_version", sa.Text, nullable=False),
    sa.Column("created_at", UtcTimestamp, nullable=False),
    sa.Column("result", sa.Text, nullable=False),
    sa.Column("phantom_text", sa.Text),
    sa.Column("phantom_format", sa.Text),
    sa.CheckConstraint("view IN ('AP', 'LAT')", name="calibrations_view_check"),
    sa.CheckConstraint("n_images >= 1", name="calibrations_n_images_check"),
    sa.Index("calibrations_by_serial", "serial", "view", "created_at"),
)


def _join(name: str, left: tuple[str, str], right: tuple[str, str], *,
          index: str | None = None) -> sa.Table:
    """A link table ``(column, table)`` x 2: both ids are the key; deleted with its owner."""
    args = [
        sa.Column(left[0], sa.Integer, _fk(f"{left[1]}.id", ondelete="CASCADE"),
                  primary_key=True, autoincrement=False),
        sa.Column(right[0], sa.Integer, _fk(f"{right[1]}.id"), primary_key=True,
                  autoincrement=False),
    ]
    if index:
        args.append(sa.Index(index, right[0]))
    return sa.Table(name, metadata, *args, sqlite_with_rowid=False)


calibration_acquisitions = _join(
    "calibration_acquisitions", ("calibration_id", "calibrations"),
    ("acquisition_id", "acquisitions"), index="calibration_acquisitions_by_acquisition",
)

studies = sa.Table(
    "studies", metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("serial", sa.Text, _fk("devices.serial"), nullable=False),
    sa.Column("verdict", sa.Text, nullable=False),
    sa.Column("bound_focal_px", sa.Float),
    sa.Column("bound_pp_px", sa.Float),
    sa.Column("criteria", sa.Text, nullable=False, server_default="{}"),
    sa.Column("carmcheck_version", sa.Text, nullable=False),
    sa.Column("created_at", UtcTimestamp, nullable=False),
    sa.Column("result", sa.Text, nullable=False),
    sa.CheckConstraint("length(verdict) > 0", name="studies_verdict_check"),
    sa.Index("studies_by_serial", "serial", "created_at"),
)

study_calibrations = _join("study_calibrations", ("study_id", "studies"),
                           ("calibration_id", "calibrations"))

checks = sa.Table(
    "checks", metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("serial", sa.Text, _fk("devices.serial"), nullable=False),
    sa.Column("verdict", sa.Text, nullable=False),
    sa.Column("rmse_mm", sa.Float),
    sa.Column("reprojection_px", sa.Float),
    sa.Column("drift_f_px", sa.Float),
    sa.Column("drift_pp_px", sa.Float),
    sa.Column("study_id", sa.Integer, _fk("studies.id")),
    sa.Column("carmcheck_version", sa.Text, nullable=False),
    sa.Column("created_at", UtcTimestamp, nullable=False),
    sa.Column("result", sa.Text, nullable=False),
    sa.CheckConstraint("length(verdict) > 0", name="checks_verdict_check"),
    sa.Index("checks_by_serial", "serial", "created_at"),
)

check_acquisitions = _join("check_acquisitions", ("check_id", "checks"),
                           ("acquisition_id", "acquisitions"))
check_calibrations = _join("check_calibrations", ("check_id", "checks"),
                           ("calibration_id", "calibrations"))

baseline_promotions = sa.Table(
    "baseline_promotions", metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("serial", sa.Text, _fk("devices.serial"), nullable=False),
    sa.Column("view", sa.Text, nullable=False),
    sa.Column("calibration_id", sa.Integer, _fk("calibrations.id"), nullable=False),
    sa.Column("previous_calibration_id", sa.Integer, _fk("calibrations.id")),
    sa.Column("note", sa.Text),
    sa.Column("carmcheck_version", sa.Text, nullable=False),
    sa.Column("created_at", UtcTimestamp, nullable=False),
    sa.CheckConstraint("view IN ('AP', 'LAT')", name="baseline_promotions_view_check"),
    sa.Index("baseline_promotions_by_serial", "serial", "view", "created_at"),
)

#: the record tables in an order that satisfies every foreign key (export / import order)
DATA_TABLES = (
    devices, acquisitions, calibrations, calibration_acquisitions, studies, study_calibrations,
    checks, check_acquisitions, check_calibrations, baseline_promotions,
)
#: the columns that hold JSON text
JSON_COLUMNS = {
    "acquisitions": ("tags", "detections"),
    "calibrations": ("result",),
    "studies": ("criteria", "result"),
    "checks": ("result",),
}
