"""Retrieval equals a brute-force cosine ranking; warm_start equals the softmax-weighted sum by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from memory_store import InvalidInputError, fingerprint
from memory_store import index as index_module
from memory_store import store as store_module
from memory_store.index import CoarseIndex, empty_index, normalize
from memstore_helpers import DIM, make_embedding, make_metadata, make_state_dict


def brute_force(embeddings: np.ndarray, ids: list[int], query: np.ndarray, k: int) -> tuple[list[int], np.ndarray]:
    unit = embeddings / np.linalg.norm(embeddings, axis=1, keepdims=True)
    cosines = unit.astype(np.float64) @ (query / np.linalg.norm(query)).astype(np.float64)
    order = np.argsort(-cosines, kind="stable")[:k]
    return [ids[i] for i in order], cosines[order]


@pytest.fixture(params=["exact scan", "coarse first pass"])
def scan(request, monkeypatch):
    """Both search paths: the exact index alone, and the certified 8-bit first pass from 1 entry on."""
    if request.param == "coarse first pass":
        monkeypatch.setattr(store_module, "COARSE_FROM", 1)
    return request.param


def test_retrieve_matches_numpy_brute_force(store, scan):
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


def test_neighbour_weights_are_numpys_softmax_bit_for_bit():
    from memory_store.mixing import neighbour_weights

    rng = np.random.default_rng(11)
    for k in (1, 2, 3, 5, 8, 9, 17):
        for tau in (0.1, 1, 0.003, 2.5):
            cosines = rng.uniform(-1, 1, size=k).astype(np.float32).tolist()  # what a search returns
            logits = np.asarray(cosines, dtype=np.float64) / tau
            want = np.exp(logits - logits.max())
            want = want / want.sum()
            got = neighbour_weights(cosines, tau)
            assert got.dtype == np.float64 and got.tobytes() == want.tobytes(), (k, tau)


def _coarse_and_exact(vectors: np.ndarray) -> tuple[CoarseIndex, object]:
    exact = empty_index(vectors.shape[1])
    exact.add_with_ids(normalize(vectors), np.arange(100, 100 + len(vectors), dtype=np.int64))
    return CoarseIndex(exact), exact


def test_the_coarse_pass_answers_only_what_the_exact_scan_answers():
    rng = np.random.default_rng(13)
    coarse, exact = _coarse_and_exact(rng.normal(size=(3000, 384)))
    answered = 0
    for i in range(60):
        noise = 0.05 if i % 2 else 1.0  # near an entry, or anywhere
        query = normalize(exact.index.reconstruct(int(rng.integers(3000)))[None] + noise * rng.normal(size=(1, 384)))
        want_cos, want_ids = exact.search(query, 3)
        got = coarse.search(query, 3)
        if got is not None:
            answered += 1
            assert got[1].tolist() == want_ids.tolist()
            np.testing.assert_allclose(got[0], want_cos, atol=1e-6)
    assert answered >= 50  # the certificate holds for ordinary embeddings, so the fast path is the usual one


def test_near_ties_within_the_quantization_error_fall_back_to_the_exact_scan(monkeypatch):
    """Entries that differ by less than an 8-bit step: the codes cannot rank them, the certificate
    fails, and the store answers from the exact index."""
    rng = np.random.default_rng(14)
    centre = rng.normal(size=384)
    vectors = centre + 1e-4 * rng.normal(size=(2000, 384))
    vectors[:50] = rng.normal(size=(50, 384))  # a spread, so the quantizer's range is wide
    coarse, exact = _coarse_and_exact(vectors)
    query = normalize(centre[None] + 1e-4 * rng.normal(size=(1, 384)))
    assert coarse.search(query, 3) is None
    monkeypatch.setattr(index_module, "_SLACK", -1.0)  # a broken certificate takes the codes' word ...
    wrong = coarse.search(query, 3)
    assert wrong is not None and wrong[1].tolist() != exact.search(query, 3)[1].tolist()  # ... and errs


def test_the_store_rebuilds_its_coarse_pass_when_entries_change(store, monkeypatch):
    monkeypatch.setattr(store_module, "COARSE_FROM", 1)
    rng = np.random.default_rng(15)
    weights = make_state_dict(0)
    ids = store.insert_many([(f"task {i}", make_embedding(rng), weights, make_metadata(i)) for i in range(100)])
    probe = make_embedding(rng)
    assert probe.tobytes() not in {store.get(i).embedding.tobytes() for i in ids}
    store.retrieve(probe, k=3)
    new = store.insert("new", probe, weights, make_metadata())
    assert store.retrieve(probe, k=1)[0].id == new
    store.delete(new)
    assert new not in [h.id for h in store.retrieve(probe, k=3)]
