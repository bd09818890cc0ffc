"""Initial schema: entries, registered base models, and the store's state row.

Revision ID: 0001
Revises:
Create Date: 2026-12-14
"""

from alembic import op
import sqlalchemy as sa

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    state = op.create_table(
        "store_state",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("generation", sa.BigInteger, nullable=False),
        sa.Column("embedding_dim", sa.Integer),
        sa.Column("encoder", sa.String(200)),
    )
    op.bulk_insert(state, [{"id": 1, "generation": 0}])
    op.create_table(
        "base_models",
        sa.Column("name", sa.String(200), primary_key=True),
        sa.Column("weights_sha256", sa.String(64), nullable=False),
        sa.Column("weights_path", sa.String(300), nullable=False),
        sa.Column("weights_bytes", sa.BigInteger, nullable=False),
        sa.Column("param_count", sa.BigInteger, nullable=False),
        sa.Column("dtype", sa.String(100), nullable=False),
        sa.Column("fingerprint", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "entries",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("instruction", sa.Text, nullable=False),
        sa.Column("embedding", sa.LargeBinary, nullable=False),
        sa.Column("embedding_dim", sa.Integer, nullable=False),
        sa.Column("encoder", sa.String(200), nullable=False),
        sa.Column("weights_sha256", sa.String(64), nullable=False),
        sa.Column("weights_path", sa.String(300), nullable=False),
        sa.Column("weights_bytes", sa.BigInteger, nullable=False),
        sa.Column("param_count", sa.BigInteger, nullable=False),
        sa.Column("dtype", sa.String(100), nullable=False),
        sa.Column("fingerprint", sa.String(64), nullable=False),
        sa.Column("base_model", sa.String(200), sa.ForeignKey("base_models.name")),
        sa.Column("success_rate", sa.Float, nullable=False),
        sa.Column("iterations", sa.Integer, nullable=False),
        sa.Column("complexity", sa.Integer, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("tags", sa.JSON, nullable=False),
        sqlite_autoincrement=True,
    )


def downgrade() -> None:
    op.drop_table("entries")
    op.drop_table("base_models")
    op.drop_table("store_state")
