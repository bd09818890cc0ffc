"""Group-relative advantages (GRPO) and SimpleVLA-RL's filter of groups without signal.

A group is the G rollouts that started from one initial state. Within a group,

    A_i = (R_i - mean_group(R)) / (max(std_group(R), std_floor) + eps)

with the unbiased standard deviation (as veRL, which SimpleVLA-RL builds on). The floor is part
of this project's recipe, not SimpleVLA-RL's: without it a group whose dense rewards differ by
millimetres is blown up to the same +-1 scale as a success-vs-failure contrast, so noise gets the
weight of signal. ``std_floor=0`` is the plain GRPO form (``GRPOConfig.adv_std_floor=0``). Groups
whose rewards do not differ at all carry no gradient signal and only add noise, so they are dropped:

* every group whose reward std is ~0 (below ``min_std``): all equal, dense rewards included;
* with ``successes`` given (the binary success reward), also every group whose success rate lies
  outside ``success_bounds`` (SimpleVLA-RL keeps [0.1, 0.9]). Pass successes only for that
  reward: a dense reward keeps all-success groups whose rewards differ;
* with ``all_fail`` given (every episode's success, for any reward; ``GRPOConfig.all_fail_groups``
  "drop", the default), also every group in which no episode succeeded, so a dense reward only
  re-ranks groups that hold a success. Without it (``"keep"``) a group that failed everywhere is
  ranked by progress, the paper's ARS;
* singletons (no spread to normalise by).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable, Sequence

import numpy as np


@dataclass(frozen=True)
class GroupStats:
    group: Hashable
    size: int
    reward_mean: float
    reward_std: float
    success_rate: float | None
    kept: bool
    reason: str  # "kept", "singleton", "no reward variance", "success rate outside [lo, hi]"


@dataclass
class GroupAdvantages:
    advantages: np.ndarray  # (N,) float32; 0 for episodes of dropped groups
    keep: np.ndarray  # (N,) bool
    groups: list[GroupStats]

    @property
    def n_kept(self) -> int:
        return sum(g.kept for g in self.groups)


def normalise_group(r: np.ndarray, std: float, eps: float = 1e-6, std_floor: float = 0.0) -> np.ndarray:
    """A_i = (R_i - mean R) / (max(std, std_floor) + eps) for one group's rewards ``r``."""
    std = max(std, std_floor)
    return (r - r.mean()) / (std + eps)


def group_advantages(rewards: Sequence[float], group_ids: Sequence[Hashable], *,
                     successes: Sequence[bool] | None = None, success_bounds: tuple[float, float] = (0.1, 0.9),
                     min_std: float = 1e-6, eps: float = 1e-6, std_floor: float = 0.0,
                     all_fail: Sequence[bool] | None = None) -> GroupAdvantages:
    """Advantages per episode and which groups were kept. ``std_floor`` defaults to the plain
    GRPO form here; the update's recipe passes ``GRPOConfig.adv_std_floor``."""
    if not std_floor >= 0:
        raise ValueError(f"std_floor must be >= 0, got {std_floor}")
    rewards = np.asarray(rewards, dtype=np.float64)
    ids = list(group_ids)
    if rewards.ndim != 1 or len(ids) != len(rewards):
        raise ValueError(f"{rewards.size} rewards but {len(ids)} group ids: give one of each per episode")
    for flags in (successes, all_fail):
        if flags is not None and len(flags) != len(rewards):
            raise ValueError(f"{len(flags)} successes for {len(rewards)} episodes")
    low, high = success_bounds
    advantages = np.zeros(len(rewards))
    keep = np.zeros(len(rewards), dtype=bool)
    stats = []
    for group in dict.fromkeys(ids):
        members = np.array([i for i, g in enumerate(ids) if g == group])
        r = rewards[members]
        std = float(r.std(ddof=1)) if len(r) > 1 else 0.0
        rate = float(np.mean([successes[i] for i in members])) if successes is not None else None
        if len(r) < 2:
            reason = "singleton"
        elif std < min_std:
            reason = "no reward variance"
        elif rate is not None and not low <= rate <= high:
            reason = f"success rate outside [{low}, {high}]"
        elif all_fail is not None and not any(all_fail[i] for i in members):
            reason = "no success in the group"
        else:
            reason = "kept"
            advantages[members] = normalise_group(r, std, eps, std_floor)
            keep[members] = True
        stats.append(GroupStats(group, len(r), float(r.mean()), std, rate, reason == "kept", reason))
    return GroupAdvantages(advantages.astype(np.float32), keep, stats)
