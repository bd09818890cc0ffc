"""Every field and tensor comes back exactly as inserted, on both backends and after reopening."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
import torch

from memory_store import EntryMetadata, EntryNotFoundError, FingerprintMismatchError, fingerprint
from memstore_helpers import make_embedding, make_metadata, make_state_dict


def raw_bytes(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.contiguous().reshape(-1).view(torch.uint8)  # bit-exact, also for NaN-free float compares


def assert_same_state_dict(got: dict, want: dict) -> None:
    assert list(got) == list(want)  # the caller's order survives
    for name, tensor in want.items():
        assert got[name].dtype == tensor.dtype and got[name].shape == tensor.shape, name
        assert torch.equal(raw_bytes(got[name]), raw_bytes(tensor)), name


def test_round_trip_of_every_field_and_tensor(location):
    rng = np.random.default_rng(0)
    weights = make_state_dict(1)
    weights["tied.weight"] = weights["encoder.weight"]  # shared storage, as with tied embeddings
    weights["transposed"] = torch.randn(4, 6).t()  # not contiguous
    embedding = make_embedding(rng)
    created = datetime(2026, 5, 4, 3, 2, 1, 123456, tzinfo=timezone(timedelta(hours=2)))
    metadata = EntryMetadata(success_rate=0.8125, iterations=700, complexity=3, created_at=created,
                             tags={"suite": "libero_object", "task": 4, "nested": {"seeds": [1, 2]}})

    store = location.open()
    eid = store.insert("put the bowl on the plate", embedding, weights, metadata, encoder="enc-A")
    store.close()

    store = location.open()  # reopened: nothing was only in memory
    entry = store.get(eid)
    assert entry.id == eid and entry.instruction == "put the bowl on the plate"
    assert entry.embedding.dtype == np.float32 and entry.embedding.tobytes() == embedding.tobytes()
    assert entry.encoder == "enc-A" and entry.embedding_dim == embedding.shape[0]
    assert entry.metadata == metadata
    assert entry.metadata.created_at == created and entry.metadata.created_at.tzinfo == timezone.utc
    assert entry.quarantine_reason is None
    w = entry.weights
    assert w.fingerprint == fingerprint(weights) and w.base_model is None
    assert w.param_count == sum(t.numel() for t in weights.values())
    assert w.dtype == "bfloat16,bool,float16,float32,float64,int64"
    assert (store.weights_dir / w.path).stat().st_size == w.bytes and w.path.endswith(f"{w.sha256}.safetensors")
    assert_same_state_dict(store.load_state_dict(eid), weights)
    store.close()


def test_identical_weights_share_one_file_until_the_last_entry_goes(store):
    rng = np.random.default_rng(1)
    weights = make_state_dict(2)
    a = store.insert("task a", make_embedding(rng), weights, make_metadata())
    b = store.insert("task b", make_embedding(rng), weights, make_metadata())
    path = store.weights_dir / store.get(a).weights.path
    assert store.get(b).weights.path == store.get(a).weights.path
    store.delete(a)
    assert path.exists() and torch.equal(store.load_state_dict(b)["encoder.weight"], weights["encoder.weight"])
    store.delete(b)
    assert not path.exists() and len(store) == 0
    with pytest.raises(EntryNotFoundError, match="no entry with id"):
        store.get(a)
    with pytest.raises(EntryNotFoundError):
        store.delete(a)
    assert store.verify().ok


def test_compact_entries_store_only_what_differs_from_the_base(store):
    rng = np.random.default_rng(2)
    base = make_state_dict(3, hidden=64)
    store.register_base("bc-policy", base)
    store.register_base("bc-policy", base)  # same weights again: a no-op
    tuned = dict(base, **{"head.bias": base["head.bias"] + 1})  # only the head was trained
    eid = store.insert("adapted", make_embedding(rng), tuned, make_metadata(), base="bc-policy")
    full = store.insert("full copy", make_embedding(rng), tuned, make_metadata())
    compact, plain = store.get(eid).weights, store.get(full).weights
    assert compact.base_model == "bc-policy" and compact.bytes < plain.bytes / 5
    assert compact.fingerprint == plain.fingerprint and compact.param_count == plain.param_count
    assert_same_state_dict(store.load_state_dict(eid), tuned)

    with pytest.raises(ValueError, match="different base model is already registered"):
        store.register_base("bc-policy", tuned)
    with pytest.raises(FingerprintMismatchError, match="differs from base model 'bc-policy'"):
        store.insert("other architecture", make_embedding(rng), make_state_dict(4, hidden=9), make_metadata(), base="bc-policy")
    with pytest.raises(ValueError, match="no base model named 'nope'"):
        store.insert("x", make_embedding(rng), tuned, make_metadata(), base="nope")
    assert len(store) == 2 and store.verify().ok


def test_query_filters_and_len(store):
    rng = np.random.default_rng(3)
    small, large = make_state_dict(0), make_state_dict(0, hidden=12)
    rows = [("Open the drawer", 0.2, small), ("open the 100%_top drawer", 0.9, small), ("pick up the can", 0.95, large)]
    ids = [store.insert(text, make_embedding(rng), sd, make_metadata(success_rate=rate)) for text, rate, sd in rows]
    assert len(store) == 3
    assert [e.id for e in store.query()] == ids
    assert [e.id for e in store.query(min_success=0.9)] == ids[1:]
    assert [e.id for e in store.query(text="DRAWER")] == ids[:2]
    assert [e.id for e in store.query(text="100%_")] == [ids[1]]  # LIKE wildcards are matched literally
    assert [e.id for e in store.query(fingerprint=fingerprint(large))] == [ids[2]]
    assert [e.id for e in store.query(limit=1)] == ids[:1]
