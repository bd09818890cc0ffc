"""Temporal ensembling of action chunks (ACT, Zhao et al. 2023): an executor option.

The policy is asked at every step; each answer is a chunk of H actions for steps t..t+H-1, so up
to H chunks hold an action for the current step. The executed action is their weighted mean,

    a_t = sum_i w_i a_t^(i) / sum_i w_i,   w_i = exp(-coeff * i),

with i = 0 the oldest prediction (ACT's convention: coeff > 0 favours older chunks, coeff = 0 is a
plain mean). It smooths the hand-offs between chunks while every step still sees a fresh
observation. The executed action is then no single sampled chunk's action, so GRPO cannot credit
it: the rollout engine allows ensembling only in evaluation.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from agentic_vla.errors import ConfigError


def ensemble_weights(n: int, coeff: float) -> np.ndarray:
    """(n,) weights exp(-coeff * i), i = 0 the oldest of the n predictions, normalised to sum 1."""
    w = np.exp(-coeff * np.arange(n, dtype=np.float64))
    return w / w.sum()


def check_coeff(coeff) -> float:
    """``coeff`` as a float, or a ConfigError saying what a coefficient must be."""
    if not (isinstance(coeff, (int, float)) and not isinstance(coeff, bool) and math.isfinite(coeff)
            and coeff >= 0):
        raise ConfigError(f"temporal_ensemble_coeff must be a finite number >= 0 (ACT uses 0.01), got {coeff!r}")
    return float(coeff)


def ask_every_step(policy, coeff: float | None):
    """``policy`` set to run with temporal ensembling of coefficient ``coeff`` (asked every step);
    unchanged for None. For evaluation: the rollout engine refuses it in training."""
    if coeff is None:
        return policy
    from agentic_vla.policy.protocol import reconfigure  # protocol imports what imports this module

    return reconfigure(policy, temporal_ensemble_coeff=check_coeff(coeff), n_action_steps=1)


class TemporalEnsembler:
    """The chunks one episode has been given so far, and the ensembled action of each step."""

    def __init__(self, coeff: float) -> None:
        self.coeff = check_coeff(coeff)
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (first step, (H, action_dim) actions)

    def __call__(self, step: int, chunk: np.ndarray) -> np.ndarray:
        """Add the chunk predicted at ``step`` and return the (action_dim,) action to execute now."""
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or len(chunk) == 0:
            raise ValueError(f"a chunk is (H, action_dim) with H >= 1, got shape {chunk.shape}")
        if self._chunks and step <= self._chunks[-1][0]:
            raise ValueError(f"chunks arrive in step order: got step {step} after {self._chunks[-1][0]}")
        self._chunks.append((step, chunk))
        while self._chunks[0][0] + len(self._chunks[0][1]) <= step:  # the newest always covers `step`
            self._chunks.popleft()
        predictions = np.stack([c[step - start] for start, c in self._chunks])
        return (ensemble_weights(len(predictions), self.coeff)[:, None] * predictions).sum(0).astype(chunk.dtype)
