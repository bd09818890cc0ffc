"""Which entries to keep when the memory is over capacity: success-weighted facility location.

Entry j, kept, serves every entry i with value ``q_j * max(0, cos(i, j))``, where ``q_j`` is j's
success rate: a kept entry is worth as much as it is similar to the tasks it stands for and as
reliable as its weights proved. The kept set S maximises the coverage

    F(S) = sum_i max_{j in S} q_j * max(0, cos(i, j))

over all entries i (the whole task space must stay covered, including by failed attempts'
neighbours), chosen greedily: F is monotone submodular, so greedy is within (1 - 1/e) of the best
set. Gains are evaluated lazily (a candidate's gain can only shrink as S grows), and ties are broken
by higher success rate, then by newer entry (larger id), so the result is deterministic.
"""

from __future__ import annotations

import heapq

import numpy as np

_BLOCK = 2048  # rows per block of the similarity matrix, so memory stays O(block * n)
_EVALUATE = 128  # candidates whose gain is recomputed per step


def coverage_order(vectors: np.ndarray, quality: np.ndarray, ids: np.ndarray, count: int) -> list[tuple[int, float]]:
    """The first ``count`` greedy picks as (row, marginal gain). ``vectors`` are unit rows."""
    n = len(ids)
    # Upper bounds of every gain: the gain against an empty S, q_j * sum_i max(0, cos(i, j)).
    column_sums = np.zeros(n, dtype=np.float64)
    for start in range(0, n, _BLOCK):
        block = vectors[start : start + _BLOCK] @ vectors.T
        column_sums += np.maximum(block, 0.0).sum(axis=0, dtype=np.float64)
    heap = [(-float(quality[j] * column_sums[j]), -float(quality[j]), -int(ids[j]), j) for j in range(n)]
    heapq.heapify(heap)
    covered = np.zeros(n, dtype=np.float32)
    picks: list[tuple[int, float]] = []
    while heap and len(picks) < count:
        # Re-evaluate the most promising candidates together (one matrix product instead of many
        # matrix-vector ones). The best of them is the greedy pick if no stale bound still beats it.
        batch = [heapq.heappop(heap) for _ in range(min(_EVALUATE, len(heap)))]
        rows = np.array([item[3] for item in batch])
        served = np.maximum(vectors @ vectors[rows].T, 0.0)  # (n, batch)
        served *= quality[rows].astype(np.float32)
        gains = np.maximum(served - covered[:, None], 0.0).sum(axis=0, dtype=np.float64)
        fresh = [(-float(g), item[1], item[2], item[3]) for g, item in zip(gains, batch)]
        best = min(range(len(fresh)), key=lambda b: fresh[b][:3])
        if not heap or fresh[best][:3] <= heap[0][:3]:
            covered = np.maximum(covered, served[:, best])
            picks.append((fresh[best][3], -fresh[best][0]))
            fresh.pop(best)
        for item in fresh:  # exact now, upper bounds once ``covered`` grows
            heapq.heappush(heap, item)
    return picks
