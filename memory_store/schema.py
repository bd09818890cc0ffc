"""The tables at the head revision. ``migrations/`` creates and evolves them; a test checks that
the migrated database and these definitions agree column for column."""

from __future__ import annotations

from datetime import datetime, timezone

import sqlalchemy as sa

metadata = sa.MetaData()


class UTCDateTime(sa.TypeDecorator):
    """Aware UTC datetimes on every backend. SQLite keeps no time zone, so it stores naive UTC;
    PostgreSQL's ``timestamptz`` gets an aware value (a naive one would be read in the session's zone)."""

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        value = value.astimezone(timezone.utc)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)


# One row (id = 1). ``generation`` counts the writes that changed the set of indexed entries; the
# FAISS index file records the generation it was built at, so a stale index is one comparison away.
store_state = sa.Table(
    "store_state",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("generation", sa.BigInteger, nullable=False),
    sa.Column("embedding_dim", sa.Integer),  # fixed by the first insert
    sa.Column("encoder", sa.String(200)),
)

def _weights_columns() -> list[sa.Column]:
    """The reference to a weights file, shared by entries and base models (fresh Column objects:
    SQLAlchemy binds each to one table)."""
    return [
        sa.Column("weights_sha256", sa.String(64), nullable=False),
        sa.Column("weights_path", sa.String(300), nullable=False),
        sa.Column("weights_bytes", sa.BigInteger, nullable=False),
        sa.Column("param_count", sa.BigInteger, nullable=False),
        sa.Column("dtype", sa.String(100), nullable=False),
        sa.Column("fingerprint", sa.String(64), nullable=False),
        # XXH3-128 of the file (hex), checked on every read; NULL in rows older than revision 0003,
        # whose first read checks the sha256 instead and fills it in.
        sa.Column("weights_check", sa.String(32)),
    ]


base_models = sa.Table(
    "base_models",
    metadata,
    sa.Column("name", sa.String(200), primary_key=True),
    *_weights_columns(),
    sa.Column("created_at", UTCDateTime, nullable=False),
)

entries = sa.Table(
    "entries",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("instruction", sa.Text, nullable=False),
    sa.Column("embedding", sa.LargeBinary, nullable=False),  # float32 bytes, as inserted
    sa.Column("embedding_dim", sa.Integer, nullable=False),
    sa.Column("encoder", sa.String(200), nullable=False),
    *_weights_columns(),
    sa.Column("base_model", sa.String(200), sa.ForeignKey("base_models.name")),
    sa.Column("success_rate", sa.Float, nullable=False),
    sa.Column("iterations", sa.Integer, nullable=False),
    sa.Column("complexity", sa.Integer, nullable=False),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.Column("tags", sa.JSON, nullable=False),
    sa.Column("quarantined_at", UTCDateTime),
    sa.Column("quarantine_reason", sa.Text),
    sa.Index("ix_entries_weights_sha256", "weights_sha256"),
    sa.Index("ix_entries_fingerprint", "fingerprint"),
    # AUTOINCREMENT: SQLite must never hand out the id of a deleted entry again, because the FAISS
    # index is kept in sync by comparing id sets (PostgreSQL sequences never reuse ids anyway).
    sqlite_autoincrement=True,
)
