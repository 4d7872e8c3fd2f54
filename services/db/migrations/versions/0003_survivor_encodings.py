"""survivor encodings in their own table

Revision ID: 0003
Revises: 0002

Face encodings move out of ``survivors`` (lists and counts scan narrow rows; the biometric blob is
read only for an admin's request); ``survivors.has_encoding`` says whether one exists. Existing
encodings are copied over before the column is dropped. Indices for the emotion and status filters.
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "survivor_encodings",
        sa.Column("survivor_id", sa.Integer(), nullable=False),
        sa.Column("encoding", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(["survivor_id"], ["survivors.id"]),
        sa.PrimaryKeyConstraint("survivor_id"),
    )
    op.execute("INSERT INTO survivor_encodings (survivor_id, encoding) "
               "SELECT id, encoding FROM survivors WHERE encoding IS NOT NULL")
    with op.batch_alter_table("survivors", schema=None) as batch_op:
        batch_op.add_column(sa.Column("has_encoding", sa.Boolean(), nullable=False, server_default=sa.false()))
    op.execute("UPDATE survivors SET has_encoding = (encoding IS NOT NULL)")
    with op.batch_alter_table("survivors", schema=None) as batch_op:
        batch_op.alter_column("has_encoding", server_default=None)
        batch_op.create_index("survivors_mission_emotion", ["mission", "emotion"], unique=False)
        batch_op.create_index("survivors_mission_status", ["mission", "status"], unique=False)
        batch_op.drop_column("encoding")


def downgrade() -> None:
    with op.batch_alter_table("survivors", schema=None) as batch_op:
        batch_op.add_column(sa.Column("encoding", sa.LargeBinary(), nullable=True))
    op.execute("UPDATE survivors SET encoding = (SELECT encoding FROM survivor_encodings "
               "WHERE survivor_encodings.survivor_id = survivors.id)")
    with op.batch_alter_table("survivors", schema=None) as batch_op:
        batch_op.drop_index("survivors_mission_status")
        batch_op.drop_index("survivors_mission_emotion")
        batch_op.drop_column("has_encoding")
    op.drop_table("survivor_encodings")
