"""webhooks and their delivery outbox

Revision ID: 0004
Revises: 0003

``webhooks`` (registered URLs and their signing secrets) and the durable queue of their deliveries in
``services.common.outbox.Outbox``'s layout: ``webhook_outbox``, ``webhook_outbox_ledger``,
``webhook_outbox_failed``.
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "webhooks",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("url", sa.String(length=2048), nullable=False),
        sa.Column("secret", sa.String(length=128), nullable=False),
        sa.Column("description", sa.String(length=200), nullable=False),
        sa.Column("created_by", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_delivered_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("last_error", sa.String(length=1000), nullable=True),
        sa.Column("last_error_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_table(
        "webhook_outbox",
        sa.Column("write_id", sa.String(length=128), nullable=False),
        sa.Column("key", sa.String(length=64), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.Column("created", sa.Float(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("next_try", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("write_id"),
    )
    op.create_index("webhook_outbox_next_try", "webhook_outbox", ["next_try"], unique=False)
    op.create_table(
        "webhook_outbox_ledger",
        sa.Column("write_id", sa.String(length=128), nullable=False),
        sa.Column("key", sa.String(length=64), nullable=False),
        sa.Column("created", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("write_id"),
        sqlite_with_rowid=False,
    )
    op.create_index("webhook_outbox_ledger_key", "webhook_outbox_ledger", ["key"], unique=False)
    op.create_table(
        "webhook_outbox_failed",
        sa.Column("write_id", sa.String(length=128), nullable=False),
        sa.Column("key", sa.String(length=64), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("error", sa.String(length=1000), nullable=False),
        sa.Column("failed", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("write_id"),
    )


def downgrade() -> None:
    op.drop_table("webhook_outbox_failed")
    op.drop_index("webhook_outbox_ledger_key", table_name="webhook_outbox_ledger")
    op.drop_table("webhook_outbox_ledger")
    op.drop_index("webhook_outbox_next_try", table_name="webhook_outbox")
    op.drop_table("webhook_outbox")
    op.drop_table("webhooks")
