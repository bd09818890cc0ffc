"""The GRPO policy objective: PPO's clipped surrogate on action-token log-probabilities.

Per action token t (one of the chunk's H x 7 tokens of a decision), with A the advantage of the
episode the decision belongs to:

    ratio_t  = exp(log pi_theta(a_t | s) - log pi_old(a_t | s))
    L_clip   = token-mean over unmasked tokens of
               max(-A * ratio_t, -A * clip(ratio_t, 1 - clip_low, 1 + clip_high))
    KL_ref   = token-mean of  exp(log pi_ref - log pi_theta) - (log pi_ref - log pi_theta) - 1
               (Schulman's k3 estimator: unbiased, always >= 0)
    loss     = L_clip + kl_coef * KL_ref

The clip is asymmetric (0.2 below, 0.28 above, as SimpleVLA-RL): a larger upper bound lets the
probability of good but unlikely tokens grow faster, which keeps exploration alive. "Token mean"
averages over all unmasked tokens of the minibatch, so long episodes weigh by their decisions.
No entropy bonus (SimpleVLA-RL uses none); the entropy is reported only.
"""

from __future__ import annotations

import torch
from torch import nn

from agentic_vla.errors import ConfigError


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


class GRPOLoss(nn.Module):
    """``loss, metrics = GRPOLoss()(log_probs, old_log_probs, advantages, mask)``.

    Shapes: log-probs (B, H, D) (D = action dims), advantages (B,), mask (B, H, D) or (B, H)
    (True for tokens whose actions ran). ``metrics`` holds floats under CleanRL's keys.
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
                entropy: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        if mask.dim() == log_probs.dim() - 1:
            mask = mask.unsqueeze(-1).expand_as(log_probs)
        adv = advantages.reshape(-1, *([1] * (log_probs.dim() - 1)))

        logratio = log_probs - old_log_probs
        ratio = logratio.exp()
        pg_loss1 = -adv * ratio
        pg_loss2 = -adv * torch.clamp(ratio, 1.0 - self.clip_low, 1.0 + self.clip_high)
        policy_loss = masked_mean(torch.max(pg_loss1, pg_loss2), mask)
        loss = policy_loss

        metrics = {}
        if ref_log_probs is not None:
            log_ref_ratio = ref_log_probs - log_probs
            kl_ref = masked_mean(log_ref_ratio.exp() - log_ref_ratio - 1.0, mask)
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
