"""Prune's documented tie-breaks on constructed exact ties: equal coverage gains go to the higher
success rate, then to the newer entry (larger id). Embeddings are basis vectors, so every cosine
is exactly 0 or 1 and the gains tie exactly."""

from __future__ import annotations

import numpy as np
import torch

from memory_store.prune import coverage_order
from memstore_helpers import DIM, make_metadata


def _axis(axis: int) -> np.ndarray:
    v = np.zeros(DIM, dtype=np.float32)
    v[axis] = 1.0
    return v


def _order(layout: list[tuple[int, float]], count: int) -> list[int]:
    """Greedy picks (as ids 1..n in layout order) for entries (axis, success rate)."""
    vectors = np.stack([_axis(axis) for axis, _ in layout])
    quality = np.array([q for _, q in layout], dtype=np.float64)
    ids = np.arange(1, len(layout) + 1)
    return [int(ids[j]) for j, _ in coverage_order(vectors, quality, ids, count)]


def test_equal_gains_go_to_the_higher_success_rate():
    # Two attempts at task A (success 0.5 each, gain 0.5 * 2 = 1) and one at task B (success 1.0,
    # gain 1 * 1 = 1). The newer-entry rule alone would pick the A attempt with id 3.
    layout = [(1, 1.0), (0, 0.5), (0, 0.5)]
    assert _order(layout, 1) == [1]
    assert _order(layout, 2) == [1, 3]


def test_equal_gains_and_success_go_to_the_newer_entry():
    # Pairs of identical attempts at A and B, one attempt at C, all at success 1: A's and B's four
    # entries tie on the first pick (gain 2), A's two on the second, then C (gain 1).
    layout = [(0, 1.0), (0, 1.0), (1, 1.0), (1, 1.0), (2, 1.0)]
    assert _order(layout, 3) == [4, 2, 5]


def test_a_tie_after_the_first_pick_follows_the_same_rule():
    # C's three attempts are picked first (gain 3); then A (two attempts at 0.5) and B (one at 1.0)
    # tie at a gain of 1: B by success, then A's newer attempt.
    layout = [(0, 0.5), (1, 1.0), (0, 0.5), (2, 1.0), (2, 1.0), (2, 1.0)]
    assert _order(layout, 3) == [6, 2, 3]


def test_the_store_applies_both_tie_breaks(sqlite_location):
    with sqlite_location.open() as store:
        b = store.insert("task B", _axis(1), {"w": torch.ones(3)}, make_metadata(0, success_rate=1.0))
        a_old = store.insert("task A", _axis(0), {"w": torch.ones(3)}, make_metadata(1, success_rate=0.5))
        a_new = store.insert("task A", _axis(0), {"w": torch.ones(3)}, make_metadata(2, success_rate=0.5))
        assert store.prune(capacity=1, dry_run=True).kept == [b]
        plan = store.prune(capacity=2)
        assert plan.kept == [b, a_new] and plan.removed == [a_old]
        assert [e.id for e in store.query()] == [b, a_new]

