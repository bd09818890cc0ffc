"""The GRPO policy objective: PPO's clipped surrogate on action-token log-probabilities.

Per action token t (one of the chunk's H x 7 tokens of a decision), with A the advantage of the
episode the decision belongs to:

    ratio_t  = exp(log pi_theta(a_t | s) - log pi_old(a_t | s))
    l_t      = max(-A * ratio_t, -A * clip(ratio_t, 1 - clip_low, 1 + clip_high))
    L_clip   = sum_t w_t l_t / sum_t w_t         over the minibatch's unmasked tokens
    KL_ref   = the same weighted mean of  exp(log pi_ref - log pi_theta) - (log pi_ref - log pi_theta) - 1
               (Schulman's k3 estimator: unbiased, always >= 0)
    loss     = L_clip + kl_coef * KL_ref

(l_t: ``clipped_surrogate``; the k3 term: ``k3_kl``; w_t: ``episode_weights``; ``GRPOLoss`` puts them together.)

The clip is asymmetric (0.2 below, 0.28 above, as SimpleVLA-RL): a larger upper bound lets the
probability of good but unlikely tokens grow faster, which keeps exploration alive.

The token weights w_t (``GRPOConfig.loss_aggregation``):

* ``"token"``: w_t = 1, the token mean of SimpleVLA-RL (the old behaviour). Long episodes weigh by
  their decisions, and failures, which run to the episode cap while successes stop early, outweigh
  the successes of their own group;
* ``"episode"`` (this project's recipe): w_t = 1 / T_e for the tokens of episode e, with T_e its
  executed tokens in the whole update batch (``episode_weights``), so every episode carries the
  same total weight whatever its length.

``adv_token_net`` reports the imbalance the token mean suffers. No entropy bonus (SimpleVLA-RL
uses none); the entropy is reported only. The diagnostics (approx_kl, clipfrac, entropy) are token
means in both modes, comparable across them.
"""

from __future__ import annotations

import torch
from torch import nn

from agentic_vla.errors import ConfigError

LOSS_AGGREGATIONS = ("episode", "token")  # GRPOConfig.loss_aggregation: how token losses are averaged


def masked_mean(values: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """The mean over unmasked entries; with ``weights`` the weighted mean ``weighted_masked_mean``."""
    if weights is not None:
        return weighted_masked_mean(values, mask, weights)
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def weighted_masked_mean(values: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum(w * m * v) / sum(w * m); ``weights`` of shape (B,) (one per row) or broadcastable to values.
    0 when nothing is unmasked, as ``masked_mean``."""
    if weights.dim() == 1 and values.dim() > 1:
        weights = weights.reshape(-1, *([1] * (values.dim() - 1)))
    w = mask.to(values.dtype) * weights.to(values.dtype)
    # Weights of 1 / T_e are small: only an empty mask may hit the clamp.
    return (values * w).sum() / w.sum().clamp_min(torch.finfo(values.dtype).tiny)


def episode_weights(episode_ids: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """w = 1 / T_e per row, T_e = the sum of ``tokens`` (executed tokens per row) over the rows of
    the same episode, so that each episode's rows sum to one. Shapes (M,) -> (M,)."""
    episode_ids = episode_ids.long()
    totals = torch.zeros(int(episode_ids.max()) + 1 if len(episode_ids) else 0, dtype=torch.float64)
    totals.index_add_(0, episode_ids, tokens.to(torch.float64))
    # An episode with no executed token contributes nothing whatever its weight.
    return (1.0 / totals.clamp_min(1.0))[episode_ids].float()


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip_low: float,
                      clip_high: float) -> torch.Tensor:
    """PPO's clipped surrogate per token, to be minimised:

        l_t = max(-A * ratio_t, -A * clip(ratio_t, 1 - clip_low, 1 + clip_high))

    ``ratio`` (B, ...) = pi_theta / pi_old per token, ``advantages`` (B,) A of the row's episode."""
    adv = advantages.reshape(-1, *([1] * (ratio.dim() - 1)))
    pg_loss1 = -adv * ratio
    pg_loss2 = -adv * torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_high)
    return torch.max(pg_loss1, pg_loss2)


def k3_kl(log_ref_ratio: torch.Tensor) -> torch.Tensor:
    """Schulman's k3 estimate of KL(pi_theta || pi_ref) per token, with x = log pi_ref - log pi_theta:

        k3 = exp(x) - x - 1    (unbiased, always >= 0)"""
    return log_ref_ratio.exp() - log_ref_ratio - 1.0


def adv_token_net(advantages: torch.Tensor, tokens: torch.Tensor) -> float:
    """sum_t A_t / sum_t |A_t| over every executed token (rows' advantages repeated by ``tokens``,
    the executed tokens per row): 0 when positive and negative advantage carry equal token mass,
    -1 when only negative advantage does."""
    tokens = tokens.to(torch.float64)
    advantages = advantages.to(torch.float64)
    mass = (advantages.abs() * tokens).sum()
    return float((advantages * tokens).sum() / mass) if mass > 0 else 0.0


class GRPOLoss(nn.Module):
    """``loss, metrics = GRPOLoss()(log_probs, old_log_probs, advantages, mask)``.

    Shapes: log-probs (B, H, D) (D = action dims), advantages (B,), mask (B, H, D) or (B, H)
    (True for tokens whose actions ran), ``weights`` (B,) per-row token weights (None: the token
    mean). ``metrics`` holds floats under CleanRL's keys.
    """

    def __init__(self, clip_low: float = 0.2, clip_high: float = 0.28, kl_coef: float = 0.0) -> None:
        super().__init__()
        if not 0.0 < clip_low < 1.0 or not clip_high > 0.0:
            raise ConfigError(f"clip bounds must satisfy 0 < clip_low < 1 and clip_high > 0, got {clip_low}, {clip_high}")
        if kl_coef < 0.0:
            raise ConfigError(f"kl_coef must be >= 0, got {kl_coef}")
        self.clip_low, self.clip_high, self.kl_coef = clip_low, clip_high, kl_coef

    def forward(self, log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor,
                mask: torch.Tensor, ref_log_probs: torch.Tensor | None = None,
                entropy: torch.Tensor | None = None,
                weights: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        if mask.dim() == log_probs.dim() - 1:
            mask = mask.unsqueeze(-1).expand_as(log_probs)
        logratio = log_probs - old_log_probs
        ratio = logratio.exp()
        policy_loss = masked_mean(clipped_surrogate(ratio, advantages, self.clip_low, self.clip_high), mask, weights)
        loss = policy_loss

        metrics = {}
        if ref_log_probs is not None:
            log_ref_ratio = ref_log_probs - log_probs
            kl_ref = masked_mean(k3_kl(log_ref_ratio), mask, weights)
            loss = loss + self.kl_coef * kl_ref
            metrics["losses/kl_ref"] = kl_ref.item()
        with torch.no_grad():
            metrics["losses/policy_loss"] = policy_loss.item()
            # k3 estimate of KL(pi_old || pi_theta) and the share of tokens outside the trust region.
            metrics["losses/approx_kl"] = masked_mean((ratio - 1.0) - logratio, mask).item()
            outside = (ratio < 1.0 - self.clip_low) | (ratio > 1.0 + self.clip_high)
            metrics["losses/clipfrac"] = masked_mean(outside.float(), mask).item()
            if entropy is not None:
                metrics["losses/entropy"] = masked_mean(entropy, mask).item()
        return loss, metrics
