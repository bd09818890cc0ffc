"""The hot paths' shortcuts serve exactly what the general paths serve, and never a corrupted byte.

``warm_start`` mixes runs of tensors block by block while it hashes them (``mixing.BLOCK_BYTES``,
made tiny here so that small files span many blocks, with a partial last one); ``retrieve`` checks a
float32 query in one step and caches the fields of the rows it found.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
import xxhash

from memory_store import InvalidInputError, MemoryStore, fingerprint
from memory_store import blobs, mixing
from memory_store.blobs import _parse
from memory_store.index import empty_index, normalize, search
from memory_store.store import _query_unit, _validate_embedding
from memstore_helpers import DIM, lerp_chain, make_embedding, make_metadata, make_state_dict

HIDDEN = 50  # encoder.bias + encoder.weight: one float32 run of 300 elements, 1200 bytes
FP = fingerprint(make_state_dict(0, hidden=HIDDEN))


@pytest.fixture
def sqlite_store(sqlite_location):
    store = sqlite_location.open()
    yield store
    store.close()


@pytest.fixture(params=["serial", "overlapped"])
def tiny_blocks(monkeypatch, request):
    monkeypatch.setattr(mixing, "BLOCK_BYTES", 256)  # 64 float32 elements per block
    # Both ways of running the pass: hashing and mixing in this thread, or mixing in a second one.
    monkeypatch.setattr(mixing, "MIXING_THREAD_FROM", 0 if request.param == "overlapped" else None)
    monkeypatch.setattr(mixing, "_CPUS", 2)


@pytest.fixture(params=["fresh files", "stamped files"])
def three(sqlite_location, tiny_blocks, monkeypatch, request):
    """Three entries, nearest first. "stamped files" are old enough for their stamp to be trusted
    after one check (``blobs.RACY_NS``), so later reads skip the hash unless the file changed."""
    if request.param == "stamped files":
        monkeypatch.setattr(blobs, "RACY_NS", 5_000_000)
    store = sqlite_location.open()
    rng = np.random.default_rng(90)
    policies = [make_state_dict(seed, hidden=HIDDEN) for seed in range(3)]
    query = make_embedding(rng)
    # Nearest first: entry 0 is the query plus a little noise, entry 2 the farthest.
    embeddings = [query + scale * make_embedding(rng) for scale in (0.05, 0.3, 0.6)]
    ids = [store.insert(f"task {i}", e, p, make_metadata(i)) for i, (e, p) in enumerate(zip(embeddings, policies))]
    if request.param == "stamped files":
        time.sleep(0.02)  # older than RACY_NS, and any later write lands in another timestamp tick
    yield store, ids, policies, query
    store.close()


def test_the_block_by_block_mixture_equals_the_whole_tensor_mixture_bit_for_bit(three):
    store, ids, policies, query = three
    ws = store.warm_start(query, k=3, fingerprint=FP)
    assert [i for i, _ in ws.neighbors] == ids
    weights = np.array([w for _, w in ws.neighbors])
    assert list(ws.state_dict) == list(policies[0])
    for name, tensor in ws.state_dict.items():
        want = lerp_chain([p[name] for p in policies], weights)
        assert tensor.dtype == want.dtype and tensor.shape == want.shape
        assert torch.equal(tensor, want), name


def test_the_mixed_tensors_do_not_overlap(three):
    store, _, _, query = three
    ws = store.warm_start(query, k=3, fingerprint=FP)
    again = store.warm_start(query, k=3, fingerprint=FP).state_dict
    ws.state_dict["encoder.bias"].fill_(0)
    ws.state_dict["head.weight"].fill_(0)
    for name in ("encoder.weight", "norm.running_mean", "head.bias", "mask", "norm.num_batches_tracked"):
        assert torch.equal(ws.state_dict[name], again[name]), name


def corrupt_at(path, where: str) -> int:
    """Flip one bit of ``path`` at ``where`` in its float32 run (or at its last byte); returns the offset."""
    data = bytearray(path.read_bytes())
    specs, _, _, _ = _parse(memoryview(bytes(data)), "x")
    start, end = specs["encoder.bias"].start, specs["encoder.weight"].end
    assert specs["encoder.bias"].end == specs["encoder.weight"].start  # one run of two tensors
    assert (end - start) % mixing.BLOCK_BYTES  # ... that ends in a partial block
    offset = {"middle of a middle block": start + 2 * mixing.BLOCK_BYTES + mixing.BLOCK_BYTES // 2,
              "last partial block": end - 3,
              "last byte of the file": len(data) - 1}[where]
    data[offset] ^= 0x04
    path.write_bytes(bytes(data))
    return offset


@pytest.mark.parametrize("victim", [0, 2], ids=["nearest", "farthest"])
@pytest.mark.parametrize("where", ["middle of a middle block", "last partial block", "last byte of the file"])
def test_a_file_corrupted_inside_a_block_is_never_served_by_the_mixing_pass(three, victim, where):
    store, ids, policies, query = three
    assert len(store.warm_start(query, k=3, fingerprint=FP).neighbors) == 3  # layouts remembered: fused checks
    corrupt_at(store.weights_dir / store.get(ids[victim]).weights.path, where)
    ws = store.warm_start(query, k=3, fingerprint=FP)
    kept = [j for j in range(3) if j != victim]
    assert [i for i, _ in ws.neighbors] == [ids[j] for j in kept]
    assert any(i == ids[victim] and "check value" in why for i, why in ws.skipped)
    assert store.get(ids[victim]).quarantine_reason is not None
    weights = np.array([w for _, w in ws.neighbors])
    for name, tensor in ws.state_dict.items():
        assert torch.equal(tensor, lerp_chain([policies[j][name] for j in kept], weights)), name


def test_every_checked_file_fails_when_all_are_corrupted_and_nothing_is_served(three):
    store, ids, _, query = three
    for entry_id in ids:
        corrupt_at(store.weights_dir / store.get(entry_id).weights.path, "last partial block")
    ws = store.warm_start(query, k=3, fingerprint=FP)
    assert ws.state_dict is None and sorted(i for i, _ in ws.skipped) == ids


def test_a_failure_in_the_mixing_thread_reaches_the_caller_and_leaves_no_thread(three, monkeypatch):
    store, _, _, query = three
    real = torch.lerp

    def broken(*args, **kwargs):
        raise RuntimeError("mixing failed")

    monkeypatch.setattr(mixing.torch, "lerp", broken)
    with pytest.raises(RuntimeError, match="mixing failed"):
        store.warm_start(query, k=3, fingerprint=FP)
    monkeypatch.setattr(mixing.torch, "lerp", real)
    assert not [t for t in threading.enumerate() if t.name == "memory-store-mix"]
    assert len(store.warm_start(query, k=3, fingerprint=FP).neighbors) == 3


class _CountingXXHash:
    """Stands in for the xxhash module in ``mixing``: counts the bytes every XXH3 hasher is fed."""

    def __init__(self) -> None:
        self.bytes = 0

    def xxh3_128(self):
        counter, hasher = self, xxhash.xxh3_128()

        class Counted:
            def update(self, data) -> None:
                counter.bytes += memoryview(data).nbytes
                hasher.update(data)

            def hexdigest(self) -> str:
                return hasher.hexdigest()

        return Counted()


def test_a_stamped_file_is_hashed_once_until_it_changes(three, monkeypatch):
    store, ids, policies, query = three
    counting = _CountingXXHash()
    monkeypatch.setattr(mixing, "xxhash", counting)  # the checks fused into the mixing pass
    real_check = blobs.check_digest

    def check_digest(view):  # the checks of files verified on their own
        counting.bytes += memoryview(view).nbytes
        return real_check(view)

    monkeypatch.setattr(blobs, "check_digest", check_digest)
    first = store.warm_start(query, k=3, fingerprint=FP)
    hashed_first = counting.bytes
    assert hashed_first >= sum((store.weights_dir / store.get(i).weights.path).stat().st_size for i in ids)
    again = store.warm_start(query, k=3, fingerprint=FP)
    stamped = blobs.RACY_NS < 1e9  # the fixture's "stamped files"
    assert (counting.bytes == hashed_first) is stamped  # stamped: nothing hashed the second time
    for name in first.state_dict:
        assert torch.equal(first.state_dict[name], again.state_dict[name]), name
    if stamped:  # a rewrite with the same bytes moves the ctime: hashed again
        path = store.weights_dir / store.get(ids[1]).weights.path
        path.write_bytes(path.read_bytes())
        store.warm_start(query, k=3, fingerprint=FP)
        assert counting.bytes - hashed_first == path.stat().st_size


# ----------------------------------------------------------------------------- retrieval shortcuts

def test_normalize_is_numpys_norm_bit_for_bit():
    rng = np.random.default_rng(3)
    for shape in [(1, 384), (7, 16), (100, 5), (3, 1)]:
        x = (rng.normal(size=shape) * 10.0 ** rng.integers(-20, 20, size=(shape[0], 1))).astype(np.float32)
        with np.errstate(over="ignore"):  # the largest rows overflow float32 in both
            want = x / np.linalg.norm(x, axis=1, keepdims=True)
            assert normalize(x).tobytes() == want.tobytes()


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e3, 1e-14, 1e14])
def test_a_float32_query_takes_the_shortcut_to_the_same_unit_vector(scale):
    query = (np.random.default_rng(4).normal(size=DIM) * scale).astype(np.float32)
    general = normalize(_validate_embedding(query, check_norm=False)[None])
    assert _query_unit(query).tobytes() == general.tobytes()
    assert _query_unit(query.astype(np.float64)).tobytes() == general.tobytes()  # the general path


def test_the_direct_search_is_faiss_search_bit_for_bit():
    rng = np.random.default_rng(13)
    index = empty_index(DIM)
    index.add_with_ids(normalize(rng.normal(size=(40, DIM))), np.arange(500, 540, dtype=np.int64))
    queries = normalize(rng.normal(size=(5, DIM)))
    for k in (1, 3, 40, 45):  # more than the index holds: -1 ids, as FAISS pads them
        for got, want in zip(search(index, queries, k), index.search(queries, k)):
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), k
        for got, want in zip(search(index, queries[2:3], k), index.search(queries[2:3], k)):
            assert got.tobytes() == want.tobytes(), k


def test_the_shortcut_is_normalize_bit_for_bit_over_many_queries():
    rng = np.random.default_rng(12)
    for _ in range(3000):
        dim = int(rng.choice([1, 2, 3, DIM, 384, 385]))
        query = (rng.normal(size=dim) * 10.0 ** rng.uniform(-14, 14)).astype(np.float32)
        assert _query_unit(query).tobytes() == normalize(query[None]).tobytes()


@pytest.mark.parametrize("values, message", [
    ([np.nan] + [1.0] * (DIM - 1), "NaN or infinite"),
    ([np.inf] + [1.0] * (DIM - 1), "NaN or infinite"),
    ([np.inf, -np.inf] + [1.0] * (DIM - 2), "NaN or infinite"),
    ([0.0] * DIM, "all zeros"),
    ([1e-30] * DIM, "underflows"),
    ([1e-45] * DIM, "underflows"),
    ([3e19] * DIM, "underflows"),  # squares overflow float32: refused, as the general path does
])
def test_a_float32_query_that_cannot_be_normalised_is_refused_as_before(sqlite_store, values, message):
    store = sqlite_store
    store.insert("a task", make_embedding(np.random.default_rng(5)), make_state_dict(0), make_metadata())
    with pytest.raises(InvalidInputError, match=message):
        store.retrieve(np.array(values, dtype=np.float32), k=1)


def test_cached_hits_are_copies_and_follow_deletes(sqlite_store: MemoryStore):
    store = sqlite_store
    rng = np.random.default_rng(6)
    embeddings = [make_embedding(rng) for _ in range(4)]
    ids = [store.insert(f"task {i}", e, make_state_dict(i), make_metadata(i)) for i, e in enumerate(embeddings)]
    first = store.retrieve(embeddings[1], k=2)
    first[0].embedding[:] = 0  # a caller scribbling on a hit must not change what the next one gets
    second = store.retrieve(embeddings[1], k=2)
    assert [h.id for h in second] == [h.id for h in first]
    assert second[0].embedding.tobytes() == embeddings[1].tobytes()
    store.delete(ids[1])
    assert ids[1] not in [h.id for h in store.retrieve(embeddings[1], k=4)]
