"""Shared test data for the memory store tests (importable by the tests and by their child processes)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from memory_store import EntryMetadata

REPO_ROOT = Path(__file__).resolve().parents[2]
DIM = 16


def make_state_dict(seed: int, hidden: int = 8) -> dict[str, torch.Tensor]:
    """A small policy-like state dict holding every kind of tensor a real one has."""
    g = torch.Generator().manual_seed(seed)
    return {
        "encoder.weight": torch.randn(hidden, 5, generator=g),
        "encoder.bias": torch.randn(hidden, generator=g),
        "head.weight": torch.randn(3, hidden, generator=g).to(torch.bfloat16),
        "head.bias": torch.randn(3, generator=g).to(torch.float16),
        "norm.running_mean": torch.randn(hidden, generator=g).double(),
        "norm.num_batches_tracked": torch.tensor(seed, dtype=torch.int64),
        "mask": torch.rand(hidden, generator=g) > 0.5,
    }


def lerp_chain(tensors: list[torch.Tensor], weights: np.ndarray) -> torch.Tensor:
    """The mixture as the module documents it, one whole tensor at a time."""
    ratios = weights / np.cumsum(weights)
    head = tensors[0]
    if not head.is_floating_point() or len(tensors) == 1:
        return head.clone()
    if head.dtype in (torch.float32, torch.float64):
        mixed = torch.lerp(head, tensors[1], float(ratios[1]))
        for j in range(2, len(tensors)):
            mixed.lerp_(tensors[j], float(ratios[j]))
        return mixed
    acc = head.float()
    for j in range(1, len(tensors)):
        acc.lerp_(tensors[j].float(), float(ratios[j]))
    return acc.to(head.dtype)


def make_embedding(rng: np.random.Generator, dim: int = DIM) -> np.ndarray:
    return rng.normal(size=dim).astype(np.float32)


def make_metadata(seed: int = 0, **overrides) -> EntryMetadata:
    fields = dict(success_rate=0.5, iterations=100 + seed, complexity=1 + seed % 3, tags={"seed": seed})
    fields.update(overrides)
    return EntryMetadata(**fields)


def child_env(**extra: str) -> dict[str, str]:
    """Environment for a child Python process that must import memory_store from this checkout."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    env["OMP_NUM_THREADS"] = "1"
    env.update(extra)
    return env


def assert_consistent(store) -> None:
    """The store's invariants hold and every healthy entry's weights load."""
    report = store.verify()
    assert report.ok, report.problems
    for entry in store.query():
        store.load_state_dict(entry.id)
