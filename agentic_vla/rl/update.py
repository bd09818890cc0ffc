"""One GRPO update of a policy from recorded rollouts (the loop; the maths is in its own modules).

Input: episodes from ``agentic_vla.rollout`` run with ``EpisodeRequest(record=True)``, one
reward per episode (``agentic_vla.rl.rewards``) and one group id per episode (the initial state the
group shares). Every ``Decision`` holds the observation, the sampled chunk of tokens (H, 7), their
log-probs under the rollout policy at the rollout temperature, and ``n_executed``: how many of the
chunk's actions ran before the next decision or the end. Only those affected the environment, so
only their tokens are credited with the episode's advantage; the rest are masked out.

``grpo_update``, top to bottom:

1. A_i per episode, groups without signal dropped         ``advantages.group_advantages``
2. every decision of the kept episodes, flattened          ``build_update_batch``
3. token weights: 1 / T_e per episode, or 1 per token      ``grpo_loss.episode_weights``
4. ``epochs`` x near-equal shuffled minibatches            ``schedule.minibatches``
     loss = L_clip + kl_coef * KL_ref                      ``grpo_loss.GRPOLoss``
     AdamW step after gradient-norm clipping
     stop once approx_kl > target_kl                       ``schedule.kl_exceeded``

Log-probs are recomputed with ``policy.log_prob`` at the rollout's temperature and in eval mode
(no dropout), so that before the first step the ratio is exactly 1 (``update/initial_approx_kl``).

Logged (CleanRL's keys): ``rollout/reward_mean``, ``rollout/reward_std``, ``rollout/success_rate``,
``rollout/episode_length``, ``groups/kept``, ``groups/dropped``, ``groups/std_floored``,
``losses/policy_loss``, ``losses/approx_kl``, ``losses/clipfrac``, ``losses/entropy``,
``losses/kl_ref`` (with a reference), ``losses/adv_token_net``, ``update/grad_norm``,
``update/initial_approx_kl``, ``update/steps``, ``update/early_stopped``, ``update/decisions``,
``update/tokens``; the per-step values are averaged over the update's steps.

The recipe's mechanics beyond SimpleVLA-RL, each a ``GRPOConfig`` field whose "old" value turns it off:

=====================  ==========  ==========  ==============================================
field                  default     old         what it does
=====================  ==========  ==========  ==============================================
``adv_std_floor``      0.1         0           A = (R - mean) / max(std, floor): a group whose
                                               rewards barely differ gets small advantages
``loss_aggregation``   "episode"   "token"     each episode weighs the same in the loss, not
                                               each token (long failures would dominate)
``target_kl``          0.02        None        stop the update once a minibatch's approx_kl
                                               exceeds it (CleanRL)
``all_fail_groups``    "drop"      "keep"      drop every group in which no episode succeeded: a
                                               dense reward only re-ranks groups with a success
=====================  ==========  ==========  ==============================================

The success term of the dense rewards is the reward's (``RewardConfig.success_coef``,
``agentic_vla.rl.rewards``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Hashable, Sequence

import numpy as np
import torch

from agentic_vla.config import positive_ints
from agentic_vla.errors import ConfigError
from agentic_vla.policy.batch import PolicyInput, collate
from agentic_vla.rl.advantages import GroupStats, group_advantages
from agentic_vla.rl.grpo_loss import LOSS_AGGREGATIONS, GRPOLoss, adv_token_net, episode_weights
from agentic_vla.rl.schedule import kl_exceeded, minibatches

if TYPE_CHECKING:  # the rollout engine is not needed to update from its episodes
    from agentic_vla.rollout import Episode

logger = logging.getLogger(__name__)

ALL_FAIL_GROUPS = ("keep", "drop")


@dataclass
class GRPOConfig:
    group_size: int = 8  # rollouts per initial state
    batch_size: int = 32  # rollouts per iteration (batch_size / group_size groups)
    # Rollout sampling temperature; the update recomputes log-probs at it. Sampled rollouts should
    # succeed about as often as the greedy policy evaluation runs (results/recipe/rollout_temperature).
    temperature: float = 0.5
    # 1e-4 for the ~0.7M-parameter TinyVLA (the CPU calibration run in PLATFORM.md: KL ~0.02 per
    # iteration); SimpleVLA-RL's 5e-6 is for a 7B model.
    lr: float = 1e-4
    weight_decay: float = 0.0
    epochs: int = 2  # passes over the iteration's decisions
    minibatch_size: int = 128  # decisions per optimizer step
    clip_low: float = 0.2
    clip_high: float = 0.28
    kl_coef: float = 0.0  # > 0 needs a reference policy
    max_grad_norm: float = 1.0
    success_bounds: tuple[float, float] = (0.1, 0.9)  # SimpleVLA-RL's filter, for binary rewards
    min_group_std: float = 1e-6  # groups whose rewards differ less carry no signal
    adv_eps: float = 1e-6
    # A = (R - mean) / max(std, adv_std_floor): a group whose rewards differ by noise keeps small
    # advantages instead of being scaled up to a real contrast's. 0: plain GRPO.
    adv_std_floor: float = 0.1
    # "episode": every episode weighs the same in the loss; "token": SimpleVLA-RL's token mean.
    loss_aggregation: str = "episode"
    # Stop the update once a minibatch's approx_kl exceeds this (CleanRL); None: run every step.
    target_kl: float | None = 0.02
    # "drop": dense rewards update only on groups with a success, as binary GRPO's filter does
    # (results/efficiency/efficiency_transfer_dropfail.md); "keep": on all-fail groups too.
    all_fail_groups: str = "drop"
    seed: int = 0  # minibatch shuffling

    def __post_init__(self) -> None:
        self.success_bounds = tuple(self.success_bounds)
        positive_ints(self, "group_size", "batch_size", "epochs", "minibatch_size")
        if self.group_size < 2:
            raise ConfigError("GRPOConfig.group_size must be at least 2: advantages are relative within a group")
        if self.batch_size % self.group_size:
            raise ConfigError(f"GRPOConfig.batch_size={self.batch_size} must be a multiple of "
                              f"group_size={self.group_size} (whole groups per iteration)")
        for name in ("temperature", "lr", "max_grad_norm", "adv_eps"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"GRPOConfig.{name} must be positive, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.min_group_std < 0:
            raise ConfigError("GRPOConfig.weight_decay and min_group_std must be >= 0")
        if not _is_number(self.adv_std_floor) or not 0.0 <= self.adv_std_floor < math.inf:
            raise ConfigError(f"GRPOConfig.adv_std_floor must be a finite number >= 0 (0 turns the floor off), "
                              f"got {self.adv_std_floor!r}")
        if self.loss_aggregation not in LOSS_AGGREGATIONS:
            raise ConfigError(f"GRPOConfig.loss_aggregation must be one of {', '.join(map(repr, LOSS_AGGREGATIONS))} "
                              f"('token' is SimpleVLA-RL's token mean), got {self.loss_aggregation!r}")
        if self.target_kl is not None and (not _is_number(self.target_kl) or not 0.0 < self.target_kl < math.inf):
            raise ConfigError(f"GRPOConfig.target_kl must be a positive number, or None to never stop an update "
                              f"early, got {self.target_kl!r}")
        if self.all_fail_groups not in ALL_FAIL_GROUPS:
            raise ConfigError(f"GRPOConfig.all_fail_groups must be one of {', '.join(map(repr, ALL_FAIL_GROUPS))} "
                              f"('drop' updates only on groups with a success), got {self.all_fail_groups!r}")
        low, high = self.success_bounds
        if not 0.0 <= low <= high <= 1.0:
            raise ConfigError(f"GRPOConfig.success_bounds must satisfy 0 <= low <= high <= 1, got {self.success_bounds}")
        GRPOLoss(self.clip_low, self.clip_high, self.kl_coef)  # validates the loss coefficients

    @property
    def n_groups(self) -> int:
        return self.batch_size // self.group_size


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass
class UpdateBatch:
    """Every decision of the kept episodes, flattened: M rows."""

    inputs: PolicyInput
    tokens: torch.Tensor  # (M, H, D) long
    old_log_probs: torch.Tensor  # (M, H, D)
    mask: torch.Tensor  # (M, H) bool: the chunk position was executed
    advantages: torch.Tensor  # (M,) the episode's advantage
    episode_ids: torch.Tensor  # (M,) long: index of the decision's episode in the update's episodes
    weights: torch.Tensor | None = None  # (M,) per-token loss weight of the row (None: the token mean)

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def executed_tokens(self) -> torch.Tensor:
        """(M,) the row's tokens that count: executed chunk positions x action dims."""
        return self.mask.sum(dim=1) * self.tokens.shape[-1]

    def select(self, index: torch.Tensor) -> "UpdateBatch":
        return UpdateBatch(self.inputs.select(index), self.tokens[index], self.old_log_probs[index],
                           self.mask[index], self.advantages[index], self.episode_ids[index],
                           None if self.weights is None else self.weights[index])


def build_update_batch(episodes: Sequence[Episode], advantages: np.ndarray, keep: np.ndarray) -> UpdateBatch:
    rows = [(episode, decision, float(advantages[i])) for i, episode in enumerate(episodes) if keep[i]
            for decision in episode.decisions]
    episode_ids = torch.tensor([i for i, episode in enumerate(episodes) for _ in episode.decisions if keep[i]],
                               dtype=torch.long)
    if not rows:
        raise ValueError("no decisions to learn from: record the rollouts with EpisodeRequest(record=True)")
    # The history a decision saw travels with it: the update must score the input the rollout acted on.
    history = [d.history_obs for _, d, _ in rows]
    inputs = collate([d.obs for _, d, _ in rows], [list(e.object_names) for e, _, _ in rows],
                     [e.instruction for e, _, _ in rows], [d.suggestion for _, d, _ in rows],
                     history=history if all(h is not None for h in history) else None)
    tokens = torch.from_numpy(np.stack([d.tokens for _, d, _ in rows])).long()
    executed = torch.tensor([d.n_executed for _, d, _ in rows])
    mask = torch.arange(tokens.shape[1]).unsqueeze(0) < executed.unsqueeze(1)
    return UpdateBatch(inputs, tokens, torch.from_numpy(np.stack([d.log_probs for _, d, _ in rows])).float(),
                       mask, torch.tensor([a for _, _, a in rows], dtype=torch.float32), episode_ids)


@dataclass
class UpdateResult:
    metrics: dict[str, float]
    groups: list[GroupStats]


def make_optimizer(policy, config: GRPOConfig) -> torch.optim.Optimizer:
    """AdamW over the trainable weights. Keep one across iterations (and checkpoint its state)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)


def grpo_update(policy, episodes: Sequence[Episode], rewards: Sequence[float], group_ids: Sequence[Hashable],
                config: GRPOConfig, *, successes: Sequence[bool] | None = None,
                optimizer: torch.optim.Optimizer | None = None, reference=None,
                generator: torch.Generator | None = None) -> UpdateResult:
    """One GRPO iteration's update of ``policy`` in place; returns the logged metrics.

    ``successes``: give the episodes' success flags when ``rewards`` is the binary success reward,
    to apply SimpleVLA-RL's success-rate filter; leave None for dense rewards (see
    ``agentic_vla.rl.advantages``). ``reference``: the frozen reference policy for the KL term.
    """
    if len(episodes) != len(rewards):
        raise ValueError(f"{len(episodes)} episodes but {len(rewards)} rewards")
    if config.kl_coef > 0 and reference is None:
        raise ConfigError("GRPOConfig.kl_coef > 0 needs a reference policy (pass reference=...)")
    groups = group_advantages(rewards, group_ids, successes=successes, success_bounds=config.success_bounds,
                              min_std=config.min_group_std, eps=config.adv_eps, std_floor=config.adv_std_floor,
                              all_fail=([e.success for e in episodes] if config.all_fail_groups == "drop" else None))
    rewards = np.asarray(rewards, dtype=np.float64)
    metrics = {
        "rollout/reward_mean": float(rewards.mean()),
        "rollout/reward_std": float(rewards.std()),
        "rollout/success_rate": float(np.mean([e.success for e in episodes])),
        "rollout/episode_length": float(np.mean([e.length for e in episodes])),
        "groups/kept": float(groups.n_kept),
        "groups/dropped": float(len(groups.groups) - groups.n_kept),
        # Kept groups whose advantages the std floor shrank.
        "groups/std_floored": float(sum(g.kept and g.reward_std < config.adv_std_floor for g in groups.groups)),
        "update/steps": 0.0,
        "update/early_stopped": 0.0,
    }
    if groups.n_kept == 0:
        logger.info("GRPO update skipped: no group has reward signal (%s)",
                    "; ".join(f"{g.group}: {g.reason}" for g in groups.groups))
        return UpdateResult(metrics, groups.groups)

    policy.eval()  # no dropout: the recomputed log-probs must match the rollout's
    batch = build_update_batch(episodes, groups.advantages, groups.keep)
    if config.loss_aggregation == "episode":
        batch.weights = episode_weights(batch.episode_ids, batch.executed_tokens)
    metrics["losses/adv_token_net"] = adv_token_net(batch.advantages, batch.executed_tokens)
    loss_fn = GRPOLoss(config.clip_low, config.clip_high, config.kl_coef)
    optimizer = optimizer or make_optimizer(policy, config)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    generator = generator or torch.Generator().manual_seed(config.seed)
    logged: dict[str, list[float]] = {}
    stopped = False
    for _epoch in range(config.epochs):
        order = torch.randperm(len(batch), generator=generator)
        for index in minibatches(order, config.minibatch_size):
            mb = batch.select(index)
            log_probs = policy.log_prob(mb.inputs, mb.tokens, config.temperature)
            with torch.no_grad():
                entropy = policy.entropy(mb.inputs, config.temperature)
                ref = None if reference is None else reference.log_prob(mb.inputs, mb.tokens, config.temperature)
            loss, step_metrics = loss_fn(log_probs, mb.old_log_probs, mb.advantages, mb.mask, ref, entropy,
                                         weights=mb.weights)
            if not torch.isfinite(loss):  # stop before a NaN reaches the weights
                raise FloatingPointError(f"GRPO loss is {loss.item()} (metrics {step_metrics})")
            if not logged:
                metrics["update/initial_approx_kl"] = step_metrics["losses/approx_kl"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            step_metrics["update/grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm))
            optimizer.step()
            for key, value in step_metrics.items():
                logged.setdefault(key, []).append(value)
            if kl_exceeded(step_metrics["losses/approx_kl"], config.target_kl):
                stopped = True
                break
        if stopped:
            break

    if metrics["update/initial_approx_kl"] > 1e-3:
        logger.warning("GRPO: approx_kl %.3g before the first step: the rollout log-probs disagree with the "
                       "policy's (a different temperature than %.2f, dropout on, or a policy changed since the "
                       "rollout)", metrics["update/initial_approx_kl"], config.temperature)
    metrics.update({key: float(np.mean(values)) for key, values in logged.items()})
    metrics["update/steps"] = float(len(logged["losses/policy_loss"]))
    metrics["update/early_stopped"] = float(stopped)
    if stopped:
        logger.info("GRPO update stopped early after %d steps: approx_kl %.3g > target_kl %.3g",
                    len(logged["losses/policy_loss"]), logged["losses/approx_kl"][-1], config.target_kl)
    metrics["update/decisions"] = float(len(batch))
    metrics["update/tokens"] = float(batch.mask.sum() * batch.tokens.shape[-1])
    return UpdateResult(metrics, groups.groups)
