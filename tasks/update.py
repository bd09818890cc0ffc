"""Stage: one GRPO update of the policy from recorded rollouts, published to the Prefect UI.

The update itself (advantages, minibatches, the clipped loss, the logged metrics) is
``agentic_vla.rl.update.grpo_update``; this stage runs it and publishes its groups and metrics.
"""

from __future__ import annotations

from typing import Hashable, Sequence

import torch
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.rl.update import GRPOConfig, grpo_update
from agentic_vla.rollout import Episode
from tasks.artifacts import publish_table


@task(name="grpo-update", cache_policy=NO_CACHE)
def grpo_update_task(policy, episodes: Sequence[Episode], rewards: Sequence[float], group_ids: Sequence[Hashable],
                     config: GRPOConfig, successes: Sequence[bool] | None = None,
                     optimizer: torch.optim.Optimizer | None = None, reference=None) -> dict[str, float]:
    result = grpo_update(policy, episodes, rewards, group_ids, config, successes=successes,
                         optimizer=optimizer, reference=reference)
    publish_table([{"group": str(g.group), "size": g.size, "reward_mean": round(g.reward_mean, 4),
                    "reward_std": round(g.reward_std, 4), "success_rate": g.success_rate, "kept": g.kept,
                    "reason": g.reason} for g in result.groups], "grpo-groups", "GRPO groups and the filter")
    publish_table([{"metric": k, "value": round(v, 6)} for k, v in sorted(result.metrics.items())],
                  "grpo-metrics", "GRPO update metrics")
    return result.metrics
