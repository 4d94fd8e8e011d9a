"""devices, acquisitions, calibrations

Revision ID: 0001
Revises:

Shipped with carmcheck 0.1.0 (where it was SQL run by hand). Also creates schema_migrations, the
registry's own record of every migration applied.
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

# ISO 8601 UTC text on SQLite (as carmcheck 0.1.0 wrote it), timestamptz on PostgreSQL
TIMESTAMP = sa.Text().with_variant(sa.DateTime(timezone=True), "postgresql")


def upgrade() -> None:
    op.create_table(
        "schema_migrations",
        sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("applied_at", TIMESTAMP, nullable=False),
        sa.Column("description", sa.Text, nullable=False),
    )
    op.create_table(
        "devices",
        sa.Column("serial", sa.Text, primary_key=True),
        sa.Column("manufacturer", sa.Text),
        sa.Column("model", sa.Text),
        sa.Column("first_seen", TIMESTAMP, nullable=False),
        sa.CheckConstraint("length(serial) > 0", name="devices_serial_check"),
    )
    op.create_table(
        "acquisitions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("serial", sa.Text, sa.ForeignKey("devices.serial"), nullable=False),
        sa.Column("path", sa.Text, nullable=False),
        sa.Column("sha256", sa.Text, nullable=False, unique=True),
        sa.Column("view", sa.Text),
        sa.Column("acquired_at", sa.Text),
        sa.Column("pixel_spacing_mm", sa.Float),
        sa.Column("tags", sa.Text, nullable=False, server_default="{}"),
        sa.Column("detections", sa.Text),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.CheckConstraint("length(sha256) = 64", name="acquisitions_sha256_check"),
        sa.CheckConstraint("view IS NULL OR view IN ('AP', 'LAT')",
                           name="acquisitions_view_check"),
    )
    op.create_index("acquisitions_by_serial", "acquisitions", ["serial", "view"])
    op.create_table(
        "calibrations",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("serial", sa.Text, sa.ForeignKey("devices.serial"), nullable=False),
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
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("result", sa.Text, nullable=False),
        sa.CheckConstraint("view IN ('AP', 'LAT')", name="calibrations_view_check"),
        sa.CheckConstraint("n_images >= 1", name="calibrations_n_images_check"),
    )
    op.create_index("calibrations_by_serial", "calibrations", ["serial", "view", "created_at"])
    op.create_table(
        "calibration_acquisitions",
        sa.Column("calibration_id", sa.Integer,
                  sa.ForeignKey("calibrations.id", ondelete="CASCADE"), primary_key=True,
                  autoincrement=False),
        sa.Column("acquisition_id", sa.Integer, sa.ForeignKey("acquisitions.id"),
                  primary_key=True, autoincrement=False),
        sqlite_with_rowid=False,
    )
    op.create_index("calibration_acquisitions_by_acquisition", "calibration_acquisitions",
                    ["acquisition_id"])


def downgrade() -> None:
    raise NotImplementedError("the registry is only ever migrated forward")
