"""Opening a store migrates it: from nothing, and from a store written at the previous revision."""

from __future__ import annotations

import hashlib
from datetime import datetime, timezone

import numpy as np
import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

import migrations
from memory_store import SchemaError, schema
from memory_store.blobs import BlobStore, describe, encode, fingerprint
from memory_store.db import Database
from memstore_helpers import make_embedding, make_state_dict


def database_of(location) -> Database:
    if location.weights_dir is None:  # a folder store
        return Database(sa.URL.create("sqlite", database=f"{location.target}/memory.db"))
    return Database(location.target)


def test_empty_store_is_created_at_head_matching_the_table_definitions(location):
    store = location.open()
    with store._db.engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        assert context.get_current_revision() == "0003"
        assert compare_metadata(context, schema.metadata) == []
    assert store.stats()["schema_revision"] == "0003"
    store.close()


def test_store_written_at_previous_revision_is_upgraded_without_loss(location, tmp_path):
    # Build a 0001 store by hand: its schema, one real weights file, one row with only 0001's columns.
    if location.weights_dir is None:
        (tmp_path / "store").mkdir()
    db = database_of(location)
    with db.engine.begin() as conn:
        migrations.upgrade(conn, "0001")
    weights = make_state_dict(5)
    data = encode(weights, list(weights), base=None)
    sha = hashlib.sha256(data).hexdigest()
    blobs = BlobStore(tmp_path / ("store/weights" if location.weights_dir is None else "weights"))
    blobs.root.mkdir(parents=True, exist_ok=True)
    blobs.write(sha, data)
    embedding = make_embedding(np.random.default_rng(30))
    params, dtype = describe(weights)
    entries_0001 = sa.table("entries", *(sa.column(c.name, c.type) for c in schema.entries.columns if not c.name.startswith("quarantine")))
    with db.engine.begin() as conn:
        conn.execute(sa.update(schema.store_state).values(embedding_dim=embedding.shape[0], encoder="enc", generation=1))
        old = conn.execute(sa.insert(entries_0001).returning(sa.column("id")).values(
            instruction="old entry", embedding=embedding.tobytes(), embedding_dim=embedding.shape[0], encoder="enc",
            weights_sha256=sha, weights_path=blobs.relpath(sha), weights_bytes=len(data), param_count=params, dtype=dtype,
            fingerprint=fingerprint(weights), base_model=None, success_rate=0.75, iterations=3, complexity=2,
            created_at=datetime(2026, 1, 1, tzinfo=timezone.utc),
            tags={"v": 1},
        )).scalar_one()
    db.dispose()

    store = location.open()
    entry = store.get(old)
    assert entry.instruction == "old entry" and entry.quarantine_reason is None and entry.metadata.tags == {"v": 1}
    assert [h.id for h in store.retrieve(embedding, k=1)] == [old]
    assert store.get(old).weights.check is None  # rows from before 0003: the first read checks the sha256...
    assert all(np.array_equal(store.load_state_dict(old)[n].float(), t.float()) for n, t in weights.items())
    assert store.get(old).weights.check is not None  # ...and records the fast check value
    assert store.stats()["schema_revision"] == "0003" and store.verify().ok
    new = store.insert("new entry", make_embedding(np.random.default_rng(31)), weights, {"success_rate": 1.0, "iterations": 1})
    assert new > old and len(store) == 2
    store.close()


def test_store_from_newer_code_is_refused(sqlite_location):
    sqlite_location.open().close()
    db = database_of(sqlite_location)
    with db.engine.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = '9999'")
    db.dispose()
    with pytest.raises(SchemaError, match="revision '9999'.*newer agentic-vla"):
        sqlite_location.open()
