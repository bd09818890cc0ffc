"""Pruning keeps the successful entries that cover the task space, deterministically."""

from __future__ import annotations

import numpy as np

from memory_store.index import normalize
from memory_store.prune import coverage_order
from memstore_helpers import DIM, make_metadata, make_state_dict


def cluster_point(axis: int, rng: np.random.Generator) -> np.ndarray:
    vector = 0.02 * rng.normal(size=DIM)
    vector[axis] += 1.0
    return vector.astype(np.float32)


def test_prune_keeps_the_best_entry_of_each_task_cluster(store):
    rng = np.random.default_rng(20)
    # Three unrelated tasks (orthogonal clusters): three attempts at A, two at B, one at C.
    layout = [("A", 0, 0.9), ("A", 0, 0.5), ("A", 0, 0.2), ("B", 1, 0.8), ("B", 1, 0.7), ("C", 2, 0.6)]
    ids = {}
    for n, (task, axis, rate) in enumerate(layout):
        ids[(task, rate)] = store.insert(f"task {task}", cluster_point(axis, rng), make_state_dict(n), make_metadata(n, success_rate=rate))
    expected_kept = [ids[("A", 0.9)], ids[("B", 0.8)], ids[("C", 0.6)]]  # in greedy order: biggest cluster first

    plan = store.prune(capacity=3, dry_run=True)
    assert plan.dry_run and plan.kept == expected_kept and len(store) == 6
    assert sorted(plan) == sorted(ids[key] for key in [("A", 0.5), ("A", 0.2), ("B", 0.7)])
    assert "closest kept entry %d" % ids[("A", 0.9)] in plan.reasons[ids[("A", 0.2)]]
    assert store.prune(capacity=3, dry_run=True) == plan  # deterministic

    files = {e.id: store.weights_dir / e.weights.path for e in store.query()}
    done = store.prune(capacity=3)
    assert done.removed == plan.removed and not done.dry_run
    assert [e.id for e in store.query()] == sorted(expected_kept)
    assert all(files[i].exists() == (i in expected_kept) for i in files)
    assert store.prune(capacity=3).removed == []  # at capacity: nothing to do
    assert store.verify().ok


def test_prune_to_zero_and_success_breaks_ties(store):
    rng = np.random.default_rng(21)
    point = cluster_point(0, rng)
    low = store.insert("same task", point, make_state_dict(0), make_metadata(success_rate=0.3))
    high = store.insert("same task", point, make_state_dict(1), make_metadata(success_rate=0.6))
    assert store.prune(capacity=1).kept == [high]
    assert store.prune(capacity=0).removed == [high] and len(store) == 0
    assert low not in [e.id for e in store.query()]


def naive_greedy(vectors: np.ndarray, quality: np.ndarray, ids: np.ndarray, count: int) -> list[int]:
    """The textbook greedy on the full similarity matrix, with the same tie-break."""
    served = quality[None, :] * np.maximum(vectors @ vectors.T, 0.0)  # served[i, j]: i by j
    covered = np.zeros(len(ids))
    picks: list[int] = []
    for _ in range(count):
        gains = np.maximum(served - covered[:, None], 0.0).sum(axis=0)
        gains[picks] = -1.0
        best = max(range(len(ids)), key=lambda j: (gains[j], quality[j], ids[j]))
        picks.append(best)
        covered = np.maximum(covered, served[:, best])
    return picks


def test_lazy_greedy_equals_naive_greedy():
    rng = np.random.default_rng(22)
    vectors = normalize(rng.normal(size=(300, 8)))
    quality = rng.choice([0.0, 0.25, 0.5, 1.0], size=300)  # repeated values: ties must resolve the same
    ids = np.arange(1, 301)
    lazy = [j for j, _ in coverage_order(vectors, quality, ids, 40)]
    assert lazy == naive_greedy(vectors, quality, ids, 40)
