"""phantom files with calibrations, baseline promotions

Revision ID: 0003
Revises: 0002

Each calibration keeps the text of its phantom file (``phantom_text``, ``phantom_format``: "json"
or "yaml"), so that perturb, check and report use the baseline's phantom; calibrations stored
before keep NULL there. ``baseline_promotions`` records ``carmcheck registry promote``: the
baseline of a serial and view is the calibration of the latest event among its calibrations
stored without --no-baseline and its promotions. Nothing existing is rewritten.
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

TIMESTAMP = sa.Text().with_variant(sa.DateTime(timezone=True), "postgresql")


def upgrade() -> None:
    # plain ADD COLUMN on both backends (no table rebuild on SQLite)
    op.add_column("calibrations", sa.Column("phantom_text", sa.Text))
    op.add_column("calibrations", sa.Column("phantom_format", sa.Text))
    op.create_table(
        "baseline_promotions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("serial", sa.Text, sa.ForeignKey("devices.serial"), nullable=False),
        sa.Column("view", sa.Text, nullable=False),
        sa.Column("calibration_id", sa.Integer, sa.ForeignKey("calibrations.id"),
                  nullable=False),
        sa.Column("previous_calibration_id", sa.Integer, sa.ForeignKey("calibrations.id")),
        sa.Column("note", sa.Text),
        sa.Column("carmcheck_version", sa.Text, nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.CheckConstraint("view IN ('AP', 'LAT')", name="baseline_promotions_view_check"),
    )
    op.create_index("baseline_promotions_by_serial", "baseline_promotions",
                    ["serial", "view", "created_at"])


def downgrade() -> None:
    raise NotImplementedError("the registry is only ever migrated forward")
