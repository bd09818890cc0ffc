"""Bad input is refused with a message that says what to change, and nothing is written."""

from __future__ import annotations

from datetime import datetime

import numpy as np
import pytest
import torch

from memory_store import EntryMetadata, FingerprintMismatchError, InvalidInputError
from memstore_helpers import DIM, make_embedding, make_metadata, make_state_dict

GOOD = dict(instruction="put the can in the basket", embedding=np.ones(DIM, dtype=np.float32), state_dict=make_state_dict(0), metadata=make_metadata())

BAD_INSERTS = {
    "wrong dimension": (dict(embedding=np.ones(DIM + 1)), "17 dimensions but this store holds 16"),
    "NaN embedding": (dict(embedding=np.full(DIM, np.nan)), "NaN or infinite"),
    "inf after float32": (dict(embedding=np.full(DIM, 1e39)), "NaN or infinite"),
    "zero embedding": (dict(embedding=np.zeros(DIM)), "all zeros"),
    "2-D embedding": (dict(embedding=np.ones((1, DIM))), "one non-empty vector"),
    "text embedding": (dict(embedding=np.array(["a"] * DIM)), "real numbers"),
    "empty instruction": (dict(instruction="  "), "instruction must be a non-empty string"),
    "instruction not text": (dict(instruction=None), "instruction must be a non-empty string"),
    "numpy weights": (dict(state_dict={"w": np.ones(3)}), r"state_dict\['w'\] is a ndarray, expected a torch.Tensor"),
    "sparse weights": (dict(state_dict={"w": torch.eye(3).to_sparse()}), "dense tensor"),
    "complex weights": (dict(state_dict={"w": torch.ones(2, dtype=torch.complex128)}), "safetensors cannot store"),
    "NaN weights": (dict(state_dict={"w": torch.tensor([1.0, float("nan")])}), r"state_dict\['w'\] contains NaN"),
    "empty weights": (dict(state_dict={}), "empty"),
    "not a mapping": (dict(state_dict=[torch.ones(2)]), "must be a mapping"),
    "metadata type": (dict(metadata=0.5), "metadata must be an EntryMetadata or a dict"),
    "unknown metadata field": (dict(metadata={"success_rate": 0.5, "iterations": 1, "reward": 2}), "the fields are"),
}


@pytest.mark.parametrize("case", list(BAD_INSERTS), ids=list(BAD_INSERTS))
def test_bad_insert_is_refused_and_writes_nothing(sqlite_location, case):
    store = sqlite_location.open()
    store.insert(**GOOD)  # fixes the store's dimension at 16
    before = sorted(p.relative_to(store.weights_dir) for p in store.weights_dir.rglob("*"))
    generation = store.stats()["generation"]
    change, message = BAD_INSERTS[case]
    with pytest.raises(InvalidInputError, match=message):
        store.insert(**{**GOOD, "state_dict": make_state_dict(1), **change})  # new weights: a file it must not leave
    assert sorted(p.relative_to(store.weights_dir) for p in store.weights_dir.rglob("*")) == before
    assert len(store) == 1 and store.stats()["generation"] == generation and store.verify().ok
    store.close()


def test_batch_with_one_bad_item_writes_nothing(store):
    rng = np.random.default_rng(40)
    good = ("fine", make_embedding(rng), make_state_dict(1), make_metadata())
    with pytest.raises(InvalidInputError, match="item 1: embedding contains NaN"):
        store.insert_many([good, ("bad", np.full(DIM, np.nan), make_state_dict(2), make_metadata())])
    assert len(store) == 0 and not list(store.weights_dir.rglob("*.safetensors"))


def test_conflicting_base_model_writes_nothing(store):
    store.register_base("base", make_state_dict(0))
    files = sorted(store.weights_dir.rglob("*.safetensors"))
    with pytest.raises(InvalidInputError, match="different base model is already registered as 'base'"):
        store.register_base("base", make_state_dict(1))
    assert sorted(store.weights_dir.rglob("*.safetensors")) == files


def test_fingerprint_mismatch_against_the_base_writes_nothing(store):
    store.register_base("base", make_state_dict(0))
    files = sorted(store.weights_dir.rglob("*.safetensors"))
    with pytest.raises(FingerprintMismatchError, match="differs from base model 'base'"):
        store.insert(**{**GOOD, "state_dict": make_state_dict(0, hidden=3)}, base="base")
    assert len(store) == 0 and sorted(store.weights_dir.rglob("*.safetensors")) == files


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(success_rate=1.5, iterations=1), r"success_rate must be a number in \[0, 1\]"),
        (dict(success_rate=float("nan"), iterations=1), "success_rate"),
        (dict(success_rate=0.5, iterations=-1), "iterations must be an int >= 0"),
        (dict(success_rate=0.5, iterations=True), "iterations must be an int"),
        (dict(success_rate=0.5, iterations=1, complexity=0), "complexity must be an int >= 1"),
        (dict(success_rate=0.5, iterations=1, created_at=datetime(2026, 1, 1)), "timezone-aware"),
        (dict(success_rate=0.5, iterations=1, tags={"t": (1, 2)}), "lists instead of tuples"),
        (dict(success_rate=0.5, iterations=1, tags={"t": object()}), "tags must be JSON data"),
        (dict(success_rate=0.5, iterations=1, tags=["a"]), "tags must be a dict"),
    ],
)
def test_entry_metadata_validates_itself(fields, message):
    with pytest.raises(InvalidInputError, match=message):
        EntryMetadata(**fields)
