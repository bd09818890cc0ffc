"""The direction of the warm start: the nearer a stored task, the larger its mixing weight, the
nearest the largest, and a lower temperature leans harder on the nearest."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from memstore_helpers import DIM, make_metadata

# Cosines to the query, inserted out of order so that neither id nor insertion order can stand in
# for similarity.
COSINES = [0.5, 0.95, 0.2, 0.8]


def _embedding(cosine: float, axis: int) -> np.ndarray:
    """A unit vector at ``cosine`` to e_0, tilted towards e_axis."""
    v = np.zeros(DIM, dtype=np.float32)
    v[0], v[axis] = cosine, np.sqrt(1.0 - cosine**2)
    return v


@pytest.fixture
def filled(sqlite_location):
    store = sqlite_location.open()
    ids = [store.insert(f"task {i}", _embedding(c, axis=i + 1), {"w": torch.full((4,), float(i))}, make_metadata(i))
           for i, c in enumerate(COSINES)]
    yield store, ids
    store.close()


def _weights(store, ids, tau: float) -> dict[int, float]:
    query = np.zeros(DIM, dtype=np.float32)
    query[0] = 1.0
    ws = store.warm_start(query, k=len(ids), tau=tau, fingerprint={"w": torch.zeros(4)})
    return dict(ws.neighbors), ws.state_dict


def test_the_nearest_neighbour_gets_the_largest_weight(filled):
    store, ids = filled
    weights, state = _weights(store, ids, tau=0.1)
    by_similarity = [ids[i] for i in np.argsort(COSINES)[::-1]]
    assert sorted(weights, key=weights.get, reverse=True) == by_similarity
    assert all(weights[a] > weights[b] for a, b in zip(by_similarity, by_similarity[1:])), weights
    assert sum(weights.values()) == pytest.approx(1.0)
    # The mixed weights lie nearest to the nearest entry's (its value is its position in COSINES).
    mixed = float(state["w"][0])
    distance = {i: abs(mixed - i) for i in range(len(COSINES))}
    assert min(distance, key=distance.get) == int(np.argmax(COSINES)), (mixed, weights)


def test_a_lower_temperature_leans_harder_on_the_nearest(filled):
    store, ids = filled
    nearest, farthest = ids[int(np.argmax(COSINES))], ids[int(np.argmin(COSINES))]
    sharp, _ = _weights(store, ids, tau=0.05)
    soft, _ = _weights(store, ids, tau=1.0)
    assert sharp[nearest] > soft[nearest] > soft[farthest] > sharp[farthest]
    assert soft[nearest] < 0.5  # tau = 1 over cosines 0.2-0.95: close to uniform
