"""GRPO pieces, each its own module: group-relative advantages and the clipped policy objective.

The update stage that puts them together with a policy and an optimizer is ``tasks/update.py``.
"""

from agentic_vla.rl.advantages import GroupAdvantages, GroupStats, group_advantages
from agentic_vla.rl.grpo_loss import GRPOLoss, masked_mean

__all__ = ["GRPOLoss", "GroupAdvantages", "GroupStats", "group_advantages", "masked_mean"]
