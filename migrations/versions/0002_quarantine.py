"""Quarantine of entries whose weights fail their hash check, and indexes for the lookups by
content hash (reference counting of shared files) and by architecture fingerprint.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from alembic import op
import sqlalchemy as sa

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("entries", sa.Column("quarantined_at", sa.DateTime(timezone=True)))
    op.add_column("entries", sa.Column("quarantine_reason", sa.Text))
    op.create_index("ix_entries_weights_sha256", "entries", ["weights_sha256"])
    op.create_index("ix_entries_fingerprint", "entries", ["fingerprint"])


def downgrade() -> None:
    op.drop_index("ix_entries_fingerprint", "entries")
    op.drop_index("ix_entries_weights_sha256", "entries")
    op.drop_column("entries", "quarantine_reason")
    op.drop_column("entries", "quarantined_at")
