"""Damaged files are detected; the damaged entry is quarantined and the others keep working."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from memory_store import CorruptEntryError, fingerprint
from memstore_helpers import make_embedding, make_metadata, make_state_dict


def flip_last_byte(path) -> None:
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF  # inside the tensor data: the file still parses, only the hash tells
    os.chmod(path, 0o644)
    path.write_bytes(bytes(data))


@pytest.fixture
def filled(store):
    rng = np.random.default_rng(50)
    embeddings = [make_embedding(rng) for _ in range(3)]
    ids = [store.insert(f"task {i}", e, make_state_dict(i), make_metadata(i)) for i, e in enumerate(embeddings)]
    return store, ids, embeddings


def test_hash_mismatch_is_detected_quarantined_and_others_keep_working(filled):
    store, (bad, good1, good2), embeddings = filled
    flip_last_byte(store.weights_dir / store.get(bad).weights.path)

    report = store.verify()
    assert not report.ok and [(p.kind, p.entry_id) for p in report.problems] == [("hash_mismatch", bad)]

    with pytest.raises(CorruptEntryError, match=f"entry {bad}: weights file .* does not match its check value.*quarantined"):
        store.load_state_dict(bad)
    assert "does not match its check value" in store.get(bad).quarantine_reason and len(store) == 2
    assert bad not in [h.id for h in store.retrieve(embeddings[0], k=3)]
    torch.testing.assert_close(store.load_state_dict(good1), make_state_dict(1), rtol=0, atol=0)
    assert store.verify().ok  # quarantined: known, no longer a problem
    assert store.stats()["quarantined"] == 1


def test_warm_start_skips_a_corrupt_neighbour(filled):
    store, (bad, good1, good2), embeddings = filled
    flip_last_byte(store.weights_dir / store.get(bad).weights.path)
    ws = store.warm_start(embeddings[0], k=2, fingerprint=fingerprint(make_state_dict(0)))
    assert sorted(i for i, _ in ws.neighbors) == [good1, good2]
    assert ws.skipped[0][0] == bad and "quarantined" in ws.skipped[0][1]


def test_verify_repair_handles_missing_orphan_and_temporary_files(filled):
    store, (lost, corrupt, fine), _ = filled
    (store.weights_dir / store.get(lost).weights.path).unlink()
    flip_last_byte(store.weights_dir / store.get(corrupt).weights.path)
    orphan = store.weights_dir / "ab" / ("ab" + "0" * 62 + ".safetensors")
    orphan.parent.mkdir(exist_ok=True)
    orphan.write_bytes(b"left over")
    temp = orphan.parent / ".tmp-something.safetensors.123.abcd"
    temp.write_bytes(b"half written")
    (store.weights_dir / "index.faiss").write_bytes(b"not an index")

    kinds = sorted(p.kind for p in store.verify().problems)
    assert kinds == ["hash_mismatch", "index", "missing_weights", "orphan_file", "temp_file"]
    report = store.verify(repair=True)
    assert report.repaired and not report.ok  # it lists what it found and fixed
    assert store.verify().ok
    assert [e.id for e in store.query(include_quarantined=True)] == [corrupt, fine]
    assert not orphan.exists() and not temp.exists() and len(store) == 1


def test_missing_base_model_file_is_reported_and_repaired(store):
    rng = np.random.default_rng(51)
    base = make_state_dict(0)
    store.register_base("base", base)
    eid = store.insert("compact", make_embedding(rng), dict(base, mask=~base["mask"]), make_metadata(), base="base")
    kept = store.insert("plain", make_embedding(rng), make_state_dict(1), make_metadata())
    base_file = next(p for p in store.weights_dir.rglob("*.safetensors") if p.name.removesuffix(".safetensors") not in
                     {store.get(eid).weights.sha256, store.get(kept).weights.sha256})
    base_file.unlink()
    with pytest.raises(CorruptEntryError, match="base model 'base' of entry"):
        store.load_state_dict(eid)
    assert {p.kind for p in store.verify().problems} == {"missing_weights"}
    store.verify(repair=True)
    assert store.verify().ok and [e.id for e in store.query(include_quarantined=True)] == [kept]
