"""Retrieval equals a brute-force cosine ranking; warm_start equals the softmax-weighted sum by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from memory_store import InvalidInputError, fingerprint
from memstore_helpers import DIM, make_embedding, make_metadata, make_state_dict


def brute_force(embeddings: np.ndarray, ids: list[int], query: np.ndarray, k: int) -> tuple[list[int], np.ndarray]:
    unit = embeddings / np.linalg.norm(embeddings, axis=1, keepdims=True)
    cosines = unit.astype(np.float64) @ (query / np.linalg.norm(query)).astype(np.float64)
    order = np.argsort(-cosines, kind="stable")[:k]
    return [ids[i] for i in order], cosines[order]


def test_retrieve_matches_numpy_brute_force(store):
    rng = np.random.default_rng(10)
    embeddings = np.stack([make_embedding(rng) for _ in range(150)])
    weights = make_state_dict(0)
    ids = store.insert_many([(f"task {i}", e, weights, make_metadata(i)) for i, e in enumerate(embeddings)])
    for _ in range(10):
        query = make_embedding(rng)
        for k in (1, 3, 10):
            hits = store.retrieve(query, k=k)
            want_ids, want_cos = brute_force(embeddings, ids, query, k)
            assert [h.id for h in hits] == want_ids
            np.testing.assert_allclose([h.cosine for h in hits], want_cos, atol=1e-5)
    hit = store.retrieve(embeddings[7], k=1)[0]
    assert hit.id == ids[7] and hit.instruction == "task 7" and hit.cosine == pytest.approx(1.0, abs=1e-6)
    assert hit.embedding.tobytes() == embeddings[7].tobytes() and hit.metadata.tags == {"seed": 7}
    assert len(store.retrieve(make_embedding(rng), k=1000)) == 150


def test_index_follows_other_processes_and_heals_itself(location):
    rng = np.random.default_rng(11)
    weights = make_state_dict(0)
    writer, reader = location.open(), location.open()  # two handles, as two processes would have
    first = writer.insert("first", make_embedding(rng), weights, make_metadata())
    assert [h.id for h in reader.retrieve(writer.get(first).embedding, k=5)] == [first]
    second = writer.insert("second", make_embedding(rng), weights, make_metadata())
    writer.delete(first)
    assert [h.id for h in reader.retrieve(writer.get(second).embedding, k=5)] == [second]

    index_file = writer.weights_dir / "index.faiss"
    for damage in (lambda: index_file.unlink(), lambda: index_file.write_bytes(b"garbage"), lambda: index_file.write_bytes(index_file.read_bytes()[:-7])):
        damage()
        fresh = location.open()
        assert [h.id for h in fresh.retrieve(writer.get(second).embedding, k=5)] == [second]
        assert fresh.verify().ok
        fresh.close()
    assert writer.rebuild_index() == 1
    writer.close(), reader.close()


def test_retrieve_rejects_bad_queries(store):
    rng = np.random.default_rng(12)
    assert store.retrieve(make_embedding(rng), k=3) == []  # empty store
    store.insert("task", make_embedding(rng), make_state_dict(0), make_metadata(), encoder="enc")
    with pytest.raises(InvalidInputError, match="query has 5 dimensions but this store holds 16"):
        store.retrieve(np.ones(5), k=1)
    with pytest.raises(InvalidInputError, match="NaN"):
        store.retrieve(np.full(DIM, np.nan), k=1)
    with pytest.raises(InvalidInputError, match="k must be a positive int"):
        store.retrieve(make_embedding(rng), k=0)
    with pytest.raises(InvalidInputError, match="holds 'enc' embeddings"):
        store.retrieve(make_embedding(rng), k=1, encoder="other")


def test_warm_start_equals_hand_computed_softmax_mixture(store):
    rng = np.random.default_rng(13)
    policies = [make_state_dict(seed) for seed in range(5)]
    embeddings = [make_embedding(rng) for _ in policies]
    ids = [store.insert(f"task {i}", e, sd, make_metadata(i)) for i, (e, sd) in enumerate(zip(embeddings, policies))]
    other_arch = store.insert("other arch", rng.normal(size=DIM), make_state_dict(9, hidden=11), make_metadata())
    query = embeddings[2] + 0.3 * make_embedding(rng)

    k, tau = 3, 0.1
    ws = store.warm_start(query, k=k, tau=tau, fingerprint=policies[0])
    # By hand: cosine of each matching entry, top k, softmax(cos / tau), weighted sum per tensor.
    unit = lambda v: v / np.linalg.norm(v)
    cos = np.array([float(unit(e.astype(np.float64)) @ unit(query.astype(np.float64))) for e in embeddings])
    top = np.argsort(-cos)[:k]
    w = np.exp(cos[top] / tau - (cos[top] / tau).max())
    w /= w.sum()
    assert [i for i, _ in ws.neighbors] == [ids[j] for j in top]
    np.testing.assert_allclose([wt for _, wt in ws.neighbors], w, atol=1e-5)
    assert list(ws.state_dict) == list(policies[0])
    for name, tensor in policies[0].items():
        got = ws.state_dict[name]
        assert got.dtype == tensor.dtype and got.shape == tensor.shape
        if tensor.is_floating_point():
            want = sum(float(wj) * policies[j][name].double() for wj, j in zip(w, top))
            tolerance = {torch.bfloat16: 1e-2, torch.float16: 1e-3}.get(tensor.dtype, 1e-5)
            torch.testing.assert_close(got.double(), want, atol=tolerance, rtol=tolerance)
        else:  # integer and bool buffers come from the nearest entry
            assert torch.equal(got, policies[top[0]][name])


def test_warm_start_skips_other_architectures_and_cold_starts_when_nothing_matches(store):
    rng = np.random.default_rng(14)
    query = make_embedding(rng)
    near = store.insert("near, other arch", query, make_state_dict(0, hidden=4), make_metadata())
    far = store.insert("far, our arch", -query + 0.1 * make_embedding(rng), make_state_dict(1), make_metadata())
    ws = store.warm_start(query, k=1, tau=0.5, fingerprint=fingerprint(make_state_dict(7)))
    assert ws and [i for i, _ in ws.neighbors] == [far] and ws.neighbors[0][1] == pytest.approx(1.0)
    assert [i for i, _ in ws.skipped] == [near] and "architecture fingerprint" in ws.skipped[0][1]

    cold = store.warm_start(query, k=3, fingerprint=make_state_dict(0, hidden=5))
    assert not cold and cold.state_dict is None and cold.neighbors == [] and len(cold.skipped) == 2
    with pytest.raises(InvalidInputError, match="tau must be a positive"):
        store.warm_start(query, tau=0, fingerprint=fingerprint(make_state_dict(7)))


def test_neighbour_weights_are_the_softmax_of_cosine_over_tau_by_hand():
    import math

    from memory_store.mixing import neighbour_weights

    w = neighbour_weights([0.9, 0.8], tau=0.1)  # e^9 : e^8
    assert w == pytest.approx([1 / (1 + math.exp(-1)), math.exp(-1) / (1 + math.exp(-1))], abs=1e-12)
    w = neighbour_weights([0.5, 0.5, -0.5], tau=1.0)
    assert w == pytest.approx([1 / (2 + math.exp(-1))] * 2 + [math.exp(-1) / (2 + math.exp(-1))], abs=1e-12)
    assert neighbour_weights([1.0, -1.0], tau=0.001).tolist() == [1.0, 0.0]  # no overflow at a tiny tau
