"""Which earlier observation a policy with ``history_steps = k`` sees beside the current one.

One rule everywhere (training chunks, rollouts, DAgger's policy-driven episodes): at step t the
policy sees the observation of step t - k, and the episode's first observation while t < k (as
Diffusion Policy pads its observation window with the first frame). A rollout only observes the
steps where the policy is asked (every ``n_action_steps``), so ``ObservationHistory`` hands out the
latest recorded observation at or before t - k: the exact one when k is a multiple of the chunk
stride, the closest older one when a chunk was cut short (an exploration query).
"""

from __future__ import annotations

from bisect import bisect_right


def history_index(t: int, steps: int) -> int:
    """The step whose observation goes with step ``t``: ``max(t - steps, 0)``."""
    return max(t - steps, 0)


class ObservationHistory:
    """The observations one episode has shown the policy, by step, for queries in step order:
    ``push`` forgets those no later query can return, so an episode holds a few, not all."""

    def __init__(self, steps: int) -> None:
        if steps < 1:
            raise ValueError(f"ObservationHistory needs steps >= 1 (0 means no history), got {steps}")
        self.steps = steps
        self._steps: list[int] = []
        self._obs: list[dict] = []

    def push(self, step: int, obs: dict) -> None:
        if self._steps and step <= self._steps[-1]:
            raise ValueError(f"observation of step {step} pushed after step {self._steps[-1]}")
        self._steps.append(step)
        self._obs.append(obs)
        stale = bisect_right(self._steps, history_index(step, self.steps)) - 1
        if stale > 0:
            del self._steps[:stale], self._obs[:stale]

    def earlier(self, step: int) -> dict:
        """The latest observation at or before ``step - steps`` (the first one if none is that old),
        for a ``step`` at or after the last one pushed."""
        if not self._obs:
            raise ValueError("ObservationHistory.earlier before any observation was pushed")
        i = bisect_right(self._steps, history_index(step, self.steps)) - 1
        return self._obs[max(i, 0)]
