"""GRPO pieces, each its own module: group-relative advantages, the clipped policy objective with
its token weights, and the layout and early stop of an update's steps.

The update stage that puts them together with a policy and an optimizer is ``tasks/update.py``.
"""

from agentic_vla.rl.advantages import GroupAdvantages, GroupStats, group_advantages, normalise_group
from agentic_vla.rl.grpo_loss import (
    LOSS_AGGREGATIONS,
    GRPOLoss,
    adv_token_net,
    episode_weights,
    masked_mean,
    weighted_masked_mean,
)
from agentic_vla.rl.schedule import kl_exceeded, minibatches

__all__ = ["GRPOLoss", "GroupAdvantages", "GroupStats", "LOSS_AGGREGATIONS", "adv_token_net", "episode_weights",
           "group_advantages", "kl_exceeded", "masked_mean", "minibatches", "normalise_group",
           "weighted_masked_mean"]
