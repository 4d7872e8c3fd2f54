"""survivor face thumbnails

Revision ID: 0005
Revises: 0004

``survivor_faces``: the latest face thumbnail (a small JPEG from a sighting's ``face_jpeg``) of each
survivor, one row per survivor, for the console's survivor panel (responders and admins only).
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "survivor_faces",
        sa.Column("survivor_id", sa.Integer(), nullable=False),
        sa.Column("jpeg", sa.LargeBinary(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("time_s", sa.Float(), nullable=False),
        sa.Column("uav_id", sa.Integer(), nullable=False),
        sa.Column("write_id", sa.String(length=64), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["survivor_id"], ["survivors.id"]),
        sa.PrimaryKeyConstraint("survivor_id"),
    )


def downgrade() -> None:
    op.drop_table("survivor_faces")
