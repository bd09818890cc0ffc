"""How one GRPO update lays out its optimizer steps, and when it stops early.

* ``minibatches``: each epoch's shuffled order is split into n = ceil(M / minibatch_size) near-equal
  parts (sizes differ by at most one), not into full minibatches and a remainder: a remainder of a
  few decisions would get a full optimizer step on a noisy gradient of its own.
* ``kl_exceeded``: CleanRL's ``target_kl`` rule, checked after every minibatch step: once a
  minibatch's approx_kl (k3 of pi_old -> pi_theta, measured before its step) exceeds ``target_kl``,
  the rest of the update (all epochs) is skipped, so an update never wanders far from the policy
  that collected the data. ``target_kl=None`` disables it (``GRPOConfig.target_kl=None``, the old
  behaviour).
"""

from __future__ import annotations

import math

import torch


def minibatches(order: torch.Tensor, minibatch_size: int) -> tuple[torch.Tensor, ...]:
    """``order`` (M,) split into ceil(M / minibatch_size) parts of near-equal size, in order."""
    if minibatch_size < 1:
        raise ValueError(f"minibatch_size must be a positive integer, got {minibatch_size}")
    return torch.tensor_split(order, max(1, math.ceil(len(order) / minibatch_size)))


def kl_exceeded(approx_kl: float, target_kl: float | None) -> bool:
    """True when the update should stop: a target is set and ``approx_kl`` is above it."""
    return target_kl is not None and approx_kl > target_kl
