"""A fast integrity check value (XXH3-128 of the weights file) beside each sha256, so that reads
verify every byte they serve at memory speed; the sha256 stays the content address.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from alembic import op
import sqlalchemy as sa

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("entries", sa.Column("weights_check", sa.String(32)))
    op.add_column("base_models", sa.Column("weights_check", sa.String(32)))


def downgrade() -> None:
    op.drop_column("base_models", "weights_check")
    op.drop_column("entries", "weights_check")
