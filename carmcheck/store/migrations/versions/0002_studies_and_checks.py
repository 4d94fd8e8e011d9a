"""tolerance studies and routine checks

Revision ID: 0002
Revises: 0001

Shipped with carmcheck 0.1.0 (where it was SQL run by hand).
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

TIMESTAMP = sa.Text().with_variant(sa.DateTime(timezone=True), "postgresql")


def _link(name: str, owner: tuple[str, str], other: tuple[str, str]) -> None:
    op.create_table(
        name,
        sa.Column(owner[0], sa.Integer, sa.ForeignKey(f"{owner[1]}.id", ondelete="CASCADE"),
                  primary_key=True, autoincrement=False),
        sa.Column(other[0], sa.Integer, sa.ForeignKey(f"{other[1]}.id"), primary_key=True,
                  autoincrement=False),
        sqlite_with_rowid=False,
    )


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("serial", sa.Text, sa.ForeignKey("devices.serial"), nullable=False),
        sa.Column("verdict", sa.Text, nullable=False),
        sa.Column("bound_focal_px", sa.Float),
        sa.Column("bound_pp_px", sa.Float),
        sa.Column("criteria", sa.Text, nullable=False, server_default="{}"),
        sa.Column("carmcheck_version", sa.Text, nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("result", sa.Text, nullable=False),
        sa.CheckConstraint("length(verdict) > 0", name="studies_verdict_check"),
    )
    op.create_index("studies_by_serial", "studies", ["serial", "created_at"])
    _link("study_calibrations", ("study_id", "studies"), ("calibration_id", "calibrations"))
    op.create_table(
        "checks",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("serial", sa.Text, sa.ForeignKey("devices.serial"), nullable=False),
        sa.Column("verdict", sa.Text, nullable=False),
        sa.Column("rmse_mm", sa.Float),
        sa.Column("reprojection_px", sa.Float),
        sa.Column("drift_f_px", sa.Float),
        sa.Column("drift_pp_px", sa.Float),
        sa.Column("study_id", sa.Integer, sa.ForeignKey("studies.id")),
        sa.Column("carmcheck_version", sa.Text, nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("result", sa.Text, nullable=False),
        sa.CheckConstraint("length(verdict) > 0", name="checks_verdict_check"),
    )
    op.create_index("checks_by_serial", "checks", ["serial", "created_at"])
    _link("check_acquisitions", ("check_id", "checks"), ("acquisition_id", "acquisitions"))
    _link("check_calibrations", ("check_id", "checks"), ("calibration_id", "calibrations"))


def downgrade() -> None:
    raise NotImplementedError("the registry is only ever migrated forward")
