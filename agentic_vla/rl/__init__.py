"""The paper's learning maths, each piece its own module and each equation one function:

* ``rewards``: ARS's R = sum_k w_k Delta_k, its baselines and the controls' weights;
* ``capability``: c_k <- alpha c_k + (1 - alpha) s_k and w_k = 1 - c_k (``CapabilityTracker``);
* ``advantages``: GRPO's group-relative advantages and SimpleVLA-RL's filter;
* ``grpo_loss``: the clipped policy objective and its token weights;
* ``schedule``: the layout and early stop of an update's steps;
* ``update``: ``grpo_update``, the loop that puts them together with a policy and an optimizer;
* ``intrinsic``: the RND and ICM exploration bonuses (the paper's controls for LGE).

The Prefect stages that run them and publish their tables are ``tasks/reward.py`` and ``tasks/update.py``.
"""

from agentic_vla.rl.advantages import GroupAdvantages, GroupStats, group_advantages, normalise_group
from agentic_vla.rl.capability import CapabilityTracker, ars_weights, capability_ema
from agentic_vla.rl.grpo_loss import (
    LOSS_AGGREGATIONS,
    GRPOLoss,
    adv_token_net,
    clipped_surrogate,
    episode_weights,
    k3_kl,
    masked_mean,
    weighted_masked_mean,
)
from agentic_vla.rl.rewards import REWARD_KINDS, RewardBatch, RewardConfig, compute_rewards, update_capabilities
from agentic_vla.rl.schedule import kl_exceeded, minibatches
from agentic_vla.rl.update import GRPOConfig, UpdateBatch, UpdateResult, build_update_batch, grpo_update, make_optimizer

__all__ = ["CapabilityTracker", "GRPOConfig", "GRPOLoss", "GroupAdvantages", "GroupStats", "LOSS_AGGREGATIONS",
           "REWARD_KINDS", "RewardBatch", "RewardConfig", "UpdateBatch", "UpdateResult", "adv_token_net",
           "ars_weights", "build_update_batch", "capability_ema", "clipped_surrogate", "compute_rewards", "episode_weights",
           "group_advantages", "grpo_update", "k3_kl", "kl_exceeded", "make_optimizer", "masked_mean", "minibatches",
           "normalise_group", "update_capabilities", "weighted_masked_mean"]
