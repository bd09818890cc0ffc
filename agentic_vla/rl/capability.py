"""Per-sub-goal capability estimates c_k and the ARS weights w_k = 1 - c_k (the paper's Figure 3).

Two equations, one function each:

* ``ars_weights``:    w_k = 1 - c_k
* ``capability_ema``: c_k <- alpha * c_k + (1 - alpha) * s_k

with s_k the fraction of an iteration's trajectories that achieved sub-goal k. ``CapabilityTracker``
holds c and its history (one row per update) and applies them; Algorithm 1 updates it once per
iteration, after the policy update, so the rewards of iteration t use the capabilities of t - 1.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal


def ars_weights(capabilities: np.ndarray) -> np.ndarray:
    """w_k = 1 - c_k: a sub-goal weighs as much as the policy still has to learn of it. (K,) -> (K,)."""
    return 1.0 - np.asarray(capabilities, dtype=np.float64)


def capability_ema(capabilities: np.ndarray, rates: np.ndarray, alpha: float) -> np.ndarray:
    """c_k <- alpha * c_k + (1 - alpha) * s_k, with s_k = ``rates`` (the iteration's achievement
    rate of sub-goal k) and alpha the EMA coefficient (paper: 0.9). (K,), (K,) -> (K,)."""
    return alpha * np.asarray(capabilities, dtype=np.float64) + (1.0 - alpha) * np.asarray(rates, dtype=np.float64)


class CapabilityTracker:
    """The capabilities c_k of one task's sub-goals, updated once per iteration (``capability_ema``),
    and their ARS weights (``ars_weights``).

    c_k starts at ``initial`` (0: every sub-goal weighted fully). One update per iteration, not per
    trajectory: per trajectory, a batch of 32 would leave alpha^32 = 3% of the old estimate and c
    would only echo the last batch.
    """

    def __init__(self, subgoals: Sequence[SubGoal], alpha: float = 0.9, initial: float = 0.0) -> None:
        if not subgoals:
            raise ValueError("a capability tracker needs at least one sub-goal")
        if not 0.0 <= alpha < 1.0:
            raise ConfigError(f"alpha must lie in [0, 1), got {alpha}")
        self.subgoals = tuple(subgoals)
        self.alpha = alpha
        self.initial = float(initial)
        self.capabilities = np.full(len(subgoals), self.initial)
        self.history: list[dict] = []  # one row per update: the paper's Figure 3 curves

    @property
    def weights(self) -> np.ndarray:
        """The ARS weights w_k = 1 - c_k of the current capabilities."""
        return ars_weights(self.capabilities)

    def capabilities_at(self, updates: int) -> np.ndarray:
        """c after ``updates`` updates (the initial value for 0 or fewer)."""
        if updates <= 0:
            return np.full(len(self.subgoals), self.initial)
        return np.asarray(self.history[updates - 1]["capability"], dtype=np.float64)

    def update(self, achieved: np.ndarray, reward_weights: np.ndarray | None = None,
               reward_kind: str | None = None) -> np.ndarray:
        """``achieved``: (N, K) bool per trajectory (or (K,) success rates s_k); returns the new c.
        ``reward_weights``/``reward_kind``: the weights the iteration's rewards used, kept in the
        history for the plot when they are not ARS's."""
        achieved = np.asarray(achieved, dtype=np.float64)
        rates = achieved.mean(axis=0) if achieved.ndim == 2 else achieved
        if rates.shape != self.capabilities.shape:
            raise ValueError(f"achievement for {rates.size} sub-goals, tracker has {self.capabilities.size}")
        self.capabilities = capability_ema(self.capabilities, rates, self.alpha)
        row = {"iteration": len(self.history) + 1, "success_rate": rates.tolist(),
               "capability": self.capabilities.tolist(), "weight": self.weights.tolist()}
        if reward_weights is not None and reward_kind is not None:
            row.update(reward_kind=reward_kind, reward_weight=np.asarray(reward_weights, dtype=float).tolist())
        self.history.append(row)
        return self.capabilities

    def state_dict(self) -> dict:
        return {"subgoals": [s.to_dict() for s in self.subgoals], "alpha": self.alpha, "initial": self.initial,
                "capabilities": self.capabilities.tolist(), "history": list(self.history)}

    @classmethod
    def from_state_dict(cls, state: dict) -> "CapabilityTracker":
        tracker = cls([SubGoal.from_dict(s) for s in state["subgoals"]], state["alpha"], state.get("initial", 0.0))
        tracker.capabilities = np.asarray(state["capabilities"], dtype=np.float64)
        tracker.history = list(state["history"])
        return tracker
