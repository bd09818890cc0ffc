"""``warm_start`` keeps the weights files it read mapped for the next call, with the plan of their
mixture: what a later call serves must still be exactly the lerp chain of the bytes the paths hold
now, and a file that changed, went or became a link in between is never served from an old map.
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import pytest
import torch

from memory_store import blobs, fingerprint, mixing
from memory_store import store as store_module
from memstore_helpers import lerp_chain, make_embedding, make_metadata, make_state_dict


def many_tensors(seed: int) -> dict[str, torch.Tensor]:
    """Many small tensors of every kind, an empty one and a 0-d one among them."""
    g = torch.Generator().manual_seed(seed)
    state = {f"layer{i}.weight": torch.randn(7, 3, generator=g) for i in range(40)}
    state.update({f"layer{i}.bias": torch.randn(7, generator=g).to(torch.bfloat16) for i in range(5)})
    state["empty"] = torch.randn(0, 4, generator=g)
    state["scale"] = torch.randn((), generator=g).double()
    state["steps"] = torch.tensor(seed, dtype=torch.int32)
    return state


@pytest.fixture
def stamped(monkeypatch):
    """Files old enough after a few ms for their stamp to be trusted (``blobs.RACY_NS``)."""
    monkeypatch.setattr(blobs, "RACY_NS", 5_000_000)


def stored(location, make, count: int = 3):
    """A store with ``count`` entries of ``make(seed)``, nearest first to the returned query."""
    store = location.open()
    rng = np.random.default_rng(7)
    policies = [make(seed) for seed in range(count)]
    query = make_embedding(rng)
    ids = [store.insert(f"task {i}", query + scale * make_embedding(rng), p, make_metadata(i))
           for i, (scale, p) in enumerate(zip((0.05, 0.3, 0.6, 0.9)[:count], policies))]
    time.sleep(0.02)  # older than RACY_NS, and a later write lands in another timestamp tick
    return store, ids, policies, query


def assert_reference(ws, policies, ids) -> None:
    weights = np.array([w for _, w in ws.neighbors])
    chosen = [policies[ids.index(i)] for i, _ in ws.neighbors]
    assert list(ws.state_dict) == list(chosen[0])
    for name, tensor in ws.state_dict.items():
        want = lerp_chain([p[name] for p in chosen], weights)
        assert tensor.dtype == want.dtype and tensor.shape == want.shape, name
        assert torch.equal(tensor, want), name


def read_repeatedly(store, query, ids, policies, times):
    """``times`` warm starts, each checked against the reference mixture; their state dicts.
    The first read hashes; the later ones reuse the kept maps and their plan."""
    fp = fingerprint(policies[0])
    served = []
    for _ in range(times):
        ws = store.warm_start(query, k=3, fingerprint=fp)
        assert [i for i, _ in ws.neighbors] == ids
        assert_reference(ws, policies, ids)
        served.append(ws.state_dict)
    return served


@pytest.mark.parametrize("block_bytes", [256, mixing.BLOCK_BYTES], ids=["tiny blocks", "default blocks"])
@pytest.mark.parametrize("make", [make_state_dict, many_tensors], ids=["every dtype", "many tensors"])
def test_later_reads_serve_the_reference_mixture_bit_for_bit_in_fresh_tensors(sqlite_location, stamped, monkeypatch,
                                                                               block_bytes, make):
    monkeypatch.setattr(mixing, "BLOCK_BYTES", block_bytes)
    store, ids, policies, query = stored(sqlite_location, make)
    served = read_repeatedly(store, query, ids, policies, 4)
    assert len(store._plans) == 1
    for name, tensor in served[1].items():  # every call returns tensors of its own
        if tensor.numel():
            tensor.zero_() if tensor.dtype != torch.bool else tensor.fill_(False)
    for name in served[2]:
        assert torch.equal(served[2][name], served[3][name]), name
    store.close()
    assert not store._kept and not store._plans


@pytest.mark.parametrize("make", [make_state_dict, many_tensors], ids=["every dtype", "many tensors"])
def test_the_plan_of_a_hashing_read_serves_the_later_reads(sqlite_location, stamped, monkeypatch, make):
    store, ids, policies, query = stored(sqlite_location, make)
    fp = fingerprint(policies[0])
    built, real = [], mixing._plan
    monkeypatch.setattr(mixing, "_plan", lambda readers, names: built.append(names) or real(readers, names))
    for _ in range(3):  # the first read hashes every file, the later ones nothing
        ws = store.warm_start(query, k=3, fingerprint=fp)
        assert_reference(ws, policies, ids)
    assert len(built) == 1 and len(store._plans) == 1
    store.close()


def one_tensor(shape: tuple, dtype: torch.dtype = torch.float32):
    def make(seed: int) -> dict[str, torch.Tensor]:
        return {"weight": torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)}
    return make


def one_float_run(seed: int) -> dict[str, torch.Tensor]:
    """float32 tensors only: back to back in the file, one run."""
    g = torch.Generator().manual_seed(seed)
    return {**{f"layer{i}.weight": torch.randn(6, 4, generator=g) for i in range(5)}, "layer.bias": torch.randn(6, generator=g)}


@pytest.mark.parametrize("block_bytes", [256, mixing.BLOCK_BYTES], ids=["tiny blocks", "default blocks"])
@pytest.mark.parametrize("make", [one_tensor((20, 30)), one_tensor((600,)), one_tensor(()), one_tensor((5, 7, 3), torch.float64),
                                  one_float_run], ids=["2-d", "1-d", "0-d", "3-d float64", "one float32 run"])
def test_an_output_of_one_run_or_one_tensor_is_the_reference_mixture_in_fresh_tensors(sqlite_location, stamped, monkeypatch,
                                                                                      block_bytes, make):
    monkeypatch.setattr(mixing, "BLOCK_BYTES", block_bytes)  # tiny: the one tensor spans several blocks
    store, ids, policies, query = stored(sqlite_location, make)
    served = read_repeatedly(store, query, ids, policies, 3)
    assert all(tensor.is_contiguous() for state in served for tensor in state.values())
    for tensor in served[1].values():  # every call returns tensors of its own
        tensor.zero_()
    for name in served[2]:
        assert torch.equal(served[2][name], served[0][name]), name
    store.close()


def test_fewer_kept_maps_than_neighbours_still_serve_the_reference(sqlite_location, stamped, monkeypatch):
    monkeypatch.setattr(store_module, "KEEP_MAPPED", 2)  # each call drops maps it is still reading
    store, ids, policies, query = stored(sqlite_location, make_state_dict, count=4)
    fp = fingerprint(policies[0])
    for _ in range(3):
        ws = store.warm_start(query, k=4, fingerprint=fp)
        assert_reference(ws, policies, ids)
        assert len(store._kept) == 2 and not store._plans
    store.close()


def weights_path(store, entry_id):
    return store.weights_dir / store.get(entry_id).weights.path


def flip_last_byte(data: bytes) -> bytes:
    return data[:-1] + bytes([data[-1] ^ 0x01])


@pytest.mark.parametrize("how", ["rewritten in place", "replaced by rename"])
def test_a_kept_file_that_changed_is_hashed_again_and_not_served_when_corrupt(sqlite_location, stamped, how):
    store, ids, policies, query = stored(sqlite_location, make_state_dict)
    fp = fingerprint(policies[0])
    for _ in range(2):
        assert len(store.warm_start(query, k=3, fingerprint=fp).neighbors) == 3
    path = weights_path(store, ids[1])
    corrupt = flip_last_byte(path.read_bytes())
    if how == "rewritten in place":
        path.write_bytes(corrupt)
    else:
        other = path.with_name("replacement")
        other.write_bytes(corrupt)
        os.replace(other, path)
    ws = store.warm_start(query, k=3, fingerprint=fp)
    assert [i for i, _ in ws.neighbors] == [ids[0], ids[2]]
    assert any(i == ids[1] and "check value" in why for i, why in ws.skipped)
    assert_reference(ws, policies, ids)
    store.close()


@pytest.mark.parametrize("what", ["file", "sub-folder"])
def test_a_kept_file_or_its_sub_folder_replaced_by_a_link_is_never_served(sqlite_location, stamped, tmp_path, what):
    store, ids, policies, query = stored(sqlite_location, make_state_dict)
    fp = fingerprint(policies[0])
    for _ in range(2):
        assert len(store.warm_start(query, k=3, fingerprint=fp).neighbors) == 3
    path = weights_path(store, ids[1])
    if what == "file":  # a link to a byte-identical copy: still never read
        copy = tmp_path / "copy.safetensors"
        shutil.copy(path, copy)
        path.unlink()
        os.symlink(copy, path)
    else:  # the very same file, reached through a link: never followed
        elsewhere = tmp_path / "elsewhere"
        shutil.move(path.parent, elsewhere)
        os.symlink(elsewhere, path.parent)
    ws = store.warm_start(query, k=3, fingerprint=fp)
    assert ids[1] not in [i for i, _ in ws.neighbors] and ids[1] in [i for i, _ in ws.skipped]
    assert store.get(ids[1]).quarantine_reason is not None
    store.close()


def test_a_file_removed_by_another_process_is_not_kept_mapped(sqlite_location, stamped):
    store, ids, policies, query = stored(sqlite_location, make_state_dict)
    fp = fingerprint(policies[0])
    store.warm_start(query, k=3, fingerprint=fp)
    sha = store.get(ids[0]).weights.sha256
    assert sha in store._kept
    with sqlite_location.open() as other:
        other.delete(ids[0])
    assert not weights_path_exists(store, sha)
    ws = store.warm_start(query, k=3, fingerprint=fp)
    assert [i for i, _ in ws.neighbors] == ids[1:]
    assert sha not in store._kept
    assert_reference(ws, policies, ids)
    store.close()


def weights_path_exists(store, sha: str) -> bool:
    return (store.weights_dir / sha[:2] / f"{sha}.safetensors").exists()


def test_entries_sharing_a_base_survive_a_corrupt_neighbour_after_their_files_were_kept(sqlite_location, stamped):
    store = sqlite_location.open()
    rng = np.random.default_rng(8)
    base = make_state_dict(0)
    store.register_base("base", base)
    query = make_embedding(rng)
    near = dict(base, **{"encoder.bias": base["encoder.bias"] + 1})
    far = dict(base, **{"encoder.bias": base["encoder.bias"] - 1})
    near_id = store.insert("near", query + 0.05 * make_embedding(rng), near, make_metadata(), base="base")
    far_id = store.insert("far", query + 0.5 * make_embedding(rng), far, make_metadata(), base="base")
    time.sleep(0.02)
    fp = fingerprint(base)
    assert len(store.warm_start(query, k=2, fingerprint=fp).neighbors) == 2
    path = weights_path(store, far_id)
    path.write_bytes(flip_last_byte(path.read_bytes()))
    ws = store.warm_start(query, k=2, fingerprint=fp)  # the nearest holds the base's map the failed one shared
    assert [i for i, _ in ws.neighbors] == [near_id] and far_id in [i for i, _ in ws.skipped]
    for name, tensor in ws.state_dict.items():
        assert torch.equal(tensor, near[name]), name
    again = store.warm_start(query, k=2, fingerprint=fp)
    for name, tensor in again.state_dict.items():
        assert torch.equal(tensor, near[name]), name
    store.close()


def adapter(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"q.lora_A.weight": torch.randn(2, 6, generator=g), "q.lora_B.weight": torch.randn(6, 2, generator=g)}


def test_adapters_mix_as_their_deltas_on_every_read_and_other_architectures_linearly(sqlite_location, stamped):
    from memory_store.adapters import mix_adapters_exact

    store, ids, policies, query = stored(sqlite_location, adapter, count=2)
    for _ in range(3):
        ws = store.warm_start(query, k=2, fingerprint=fingerprint(policies[0]))
        want = mix_adapters_exact(policies, [w for _, w in ws.neighbors])
        assert [i for i, _ in ws.neighbors] == ids
        assert all(torch.equal(ws.state_dict[name], want[name]) for name in want)
    plain = [make_state_dict(seed) for seed in range(2)]
    plain_ids = [store.insert(f"plain {i}", query, p, make_metadata(i)) for i, p in enumerate(plain)]
    ws = store.warm_start(query, k=2, fingerprint=fingerprint(plain[0]))
    assert sorted(i for i, _ in ws.neighbors) == plain_ids
    assert_reference(ws, plain, plain_ids)
    store.close()


def test_searches_that_skip_the_generation_query_still_see_every_write_of_another_store(sqlite_location, stamped):
    store, ids, policies, query = stored(sqlite_location, make_state_dict)
    fp = fingerprint(policies[0])
    for _ in range(3):  # nothing changed: the later searches only ask SQLite whether anything did
        assert [h.id for h in store.retrieve(query, k=3)] == ids
    with sqlite_location.open() as other:
        newest = other.insert("closest", query, make_state_dict(9), make_metadata(9))
        assert [h.id for h in store.retrieve(query, k=1)] == [newest]
        assert [i for i, _ in store.warm_start(query, k=1, fingerprint=fp).neighbors] == [newest]
        other.delete(newest)
        assert [h.id for h in store.retrieve(query, k=3)] == ids
        other.prune(capacity=1)
        assert [h.id for h in store.retrieve(query, k=3)] == [h.id for h in other.retrieve(query, k=3)]
        assert len(store.retrieve(query, k=3)) == 1
    store.close()
