"""Weights of one architecture that mean different things are never mixed by the Experience Memory."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from memory_store import InvalidInputError, fingerprint
from memstore_helpers import make_embedding, make_metadata, make_state_dict

TAG = "policy_interface"


def test_warm_start_and_query_keep_only_entries_whose_tags_match(store):
    rng = np.random.default_rng(0)
    query = make_embedding(rng)
    near = [query + 0.01 * make_embedding(rng) for _ in range(3)]
    tags = [{TAG: "a"}, {}, {TAG: "a", "run": "x"}]
    ids = store.insert_many([(f"task {i}", e, make_state_dict(i), make_metadata(i, tags=t))
                             for i, (e, t) in enumerate(zip(near, tags))])
    fp = fingerprint(make_state_dict(0))

    mixed = store.warm_start(query, k=3, fingerprint=fp, tags={TAG: "a"})
    assert sorted(i for i, _ in mixed.neighbors) == [ids[0], ids[2]]
    assert [(i, why) for i, why in mixed.skipped] == [(ids[1], "tag policy_interface=None differs from the requested 'a'")]
    # A key an entry lacks reads as None: the default interface takes only the untagged entry.
    default = store.warm_start(query, k=3, fingerprint=fp, tags={TAG: None})
    assert [i for i, _ in default.neighbors] == [ids[1]]
    torch.testing.assert_close(default.state_dict["encoder.weight"], make_state_dict(1)["encoder.weight"])
    assert len(store.warm_start(query, k=3, fingerprint=fp).neighbors) == 3  # no filter: as before

    assert [e.id for e in store.query(tags={TAG: "a"})] == [ids[0], ids[2]]
    assert [e.id for e in store.query(tags={TAG: "a"}, limit=1)] == [ids[0]]
    assert [e.id for e in store.query(tags={TAG: None})] == [ids[1]]
    assert store.warm_start(query, k=3, fingerprint=fp, tags={TAG: "b"}).state_dict is None


def test_a_damaged_rows_tags_that_are_not_an_object_read_as_holding_no_key(sqlite_location):
    from test_memory_hostile import edit_row

    store = sqlite_location.open()
    rng = np.random.default_rng(3)
    query = make_embedding(rng)
    ids = store.insert_many([(f"task {i}", query + 0.01 * make_embedding(rng), make_state_dict(i), make_metadata(i))
                             for i in range(2)])
    edit_row(store, ids[0], tags=["not", "an", "object"])
    fp = fingerprint(make_state_dict(0))
    assert sorted(i for i, _ in store.warm_start(query, k=2, fingerprint=fp, tags={TAG: None}).neighbors) == ids
    skipped = store.warm_start(query, k=2, fingerprint=fp, tags={TAG: "a"}).skipped
    assert sorted(i for i, _ in skipped) == ids
    store.close()


def test_warm_start_refuses_tags_that_are_not_a_mapping(store):
    store.insert("task", make_embedding(np.random.default_rng(1)), make_state_dict(0), make_metadata(0))
    with pytest.raises(InvalidInputError, match="tags must be a mapping"):
        store.warm_start(make_embedding(np.random.default_rng(2)), fingerprint=make_state_dict(0), tags=["a"])


def _bins(low: float) -> dict:
    return {"action": {"low": [low] * 6 + [-1.0], "high": [1.0] * 7}}


def test_tiny_vla_interface_names_what_changes_the_meaning_of_its_weights():
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from agentic_vla.policy.protocol import weights_interface

    assert weights_interface(make_policy(TinyVLAConfig())) is None  # every stored entry's interface
    assert weights_interface(make_policy(TinyVLAConfig(n_action_steps=4))) is None  # execution only
    assert weights_interface(make_policy(TinyVLAConfig(history_scale=3.0))) is None  # no history: unread
    fitted = [weights_interface(make_policy(TinyVLAConfig(action_normalization="min_max", norm_stats=_bins(low))))
              for low in (-0.5, -0.5, -0.4)]
    assert fitted[0] is not None and fitted[0] == fitted[1] != fitted[2]
    assert weights_interface(make_policy(TinyVLAConfig(object_world_positions=False))) not in (None, fitted[0])
    with_history = [weights_interface(make_policy(TinyVLAConfig(history_steps=8, history_scale=s))) for s in (10.0, 3.0)]
    assert with_history[0] is None and with_history[1] is not None  # history_steps itself is in the shapes


def test_retrieval_never_mixes_a_policy_with_entries_of_another_interface(tmp_path):
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from tasks.memorize import memorize_policy
    from tasks.retrieve import retrieve_warm_start

    memory = str(tmp_path / "memory")
    normalised = TinyVLAConfig(action_normalization="min_max", norm_stats=_bins(-0.5))
    torch.manual_seed(0)
    stored = make_policy(normalised)
    memorize_policy(stored, "lift the cube", memory, 0.9, 1, 1, {"run": "a"})
    memorize_policy(make_policy(TinyVLAConfig()), "stack the cube", memory, 0.9, 1, 1, {"run": "b"})

    other_bins = make_policy(TinyVLAConfig(action_normalization="min_max", norm_stats=_bins(-0.4)))
    for mode in ("similarity", "random"):
        assert not retrieve_warm_start(other_bins, "lift the cube", memory, k=1, mode=mode).warm

    same = make_policy(TinyVLAConfig(action_normalization="min_max", norm_stats=_bins(-0.5)))
    retrieval = retrieve_warm_start(same, "lift the cube", memory, k=3)
    assert retrieval.warm and [n.instruction for n in retrieval.neighbours] == ["lift the cube"]
    torch.testing.assert_close(same.state_dict(), stored.state_dict())

    default = make_policy(TinyVLAConfig())
    retrieval = retrieve_warm_start(default, "lift the cube", memory, k=3, mode="random")
    assert [n.instruction for n in retrieval.neighbours] == ["stack the cube"]
