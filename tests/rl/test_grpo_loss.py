"""The clipped GRPO objective against a hand computation on fixed numbers."""

import math

import pytest
import torch

from agentic_vla.errors import ConfigError
from agentic_vla.rl import GRPOLoss, clipped_surrogate, episode_weights, k3_kl

# Two decisions (advantages +1 and -2), a chunk of 4 positions, 1 action dim. Old log-probs are 0,
# so the ratios are exp(new). The 4th position did not execute (masked) and has a ratio of 10 that
# would dominate every term if it leaked in.
RATIOS = [1.5, 0.5, 1.1, 10.0]
ADVANTAGES = [1.0, -2.0]
CLIP_LOW, CLIP_HIGH = 0.2, 0.28


def _inputs():
    new = torch.log(torch.tensor([RATIOS, RATIOS])).unsqueeze(-1).requires_grad_(True)  # (2, 4, 1)
    old = torch.zeros(2, 4, 1)
    mask = torch.tensor([[True, True, True, False]] * 2)  # (B, H): broadcast over action dims
    return new, old, torch.tensor(ADVANTAGES), mask


def _hand_term(ratio: float, adv: float) -> float:
    clipped = min(max(ratio, 1 - CLIP_LOW), 1 + CLIP_HIGH)
    return max(-adv * ratio, -adv * clipped)


def test_clipped_surrogate_per_token_matches_a_hand_computation():
    # l = max(-A r, -A clip(r, 0.8, 1.28)); A = +1: r 1.5 -> -1.28 (clipped), 0.5 -> -0.5, 1.1 -> -1.1;
    # A = -2: r 1.5 -> 3.0, 0.5 -> 1.6 (clipped), 1.1 -> 2.2.
    ratio = torch.tensor([RATIOS[:3], RATIOS[:3]])
    out = clipped_surrogate(ratio, torch.tensor(ADVANTAGES), CLIP_LOW, CLIP_HIGH)
    torch.testing.assert_close(out, torch.tensor([[-1.28, -0.5, -1.1], [3.0, 1.6, 2.2]]))


def test_k3_kl_matches_its_formula_and_is_zero_at_equal_policies():
    # x = log 2: e^x - x - 1 = 1 - ln 2; x = 0: 0.
    out = k3_kl(torch.tensor([math.log(2.0), 0.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(out, torch.tensor([1 - math.log(2.0), 0.0, math.exp(-1.0)], dtype=torch.float64))


def test_episode_weights_are_one_over_the_episodes_executed_tokens():
    # Episode 0: rows of 14 and 7 tokens, T_0 = 21; episode 1: one row of 14, T_1 = 14.
    w = episode_weights(torch.tensor([0, 0, 1]), torch.tensor([14, 7, 14]))
    torch.testing.assert_close(w, torch.tensor([1 / 21, 1 / 21, 1 / 14]))


def test_policy_loss_clipfrac_and_approx_kl_match_a_hand_computation():
    new, old, adv, mask = _inputs()
    entropy = torch.tensor([[[2.0], [4.0], [6.0], [100.0]], [[1.0], [1.0], [1.0], [100.0]]])
    loss, metrics = GRPOLoss(CLIP_LOW, CLIP_HIGH)(new, old, adv, mask, entropy=entropy)

    # By hand: A=+1: r=1.5 clipped above to -1.28; r=0.5 not clipped (-0.5); r=1.1 inside (-1.1).
    #          A=-2: r=1.5 not clipped (+3.0); r=0.5 clipped below to 0.8 (+1.6); r=1.1 (+2.2).
    assert [_hand_term(r, 1.0) for r in RATIOS[:3]] == pytest.approx([-1.28, -0.5, -1.1])
    assert [_hand_term(r, -2.0) for r in RATIOS[:3]] == pytest.approx([3.0, 1.6, 2.2])
    expected = (-1.28 - 0.5 - 1.1 + 3.0 + 1.6 + 2.2) / 6
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    assert metrics["losses/policy_loss"] == pytest.approx(expected, rel=1e-6)
    assert metrics["losses/clipfrac"] == pytest.approx(4 / 6)  # 1.5 and 0.5 lie outside [0.8, 1.28]
    k3 = sum((r - 1) - math.log(r) for r in RATIOS[:3]) / 3
    assert metrics["losses/approx_kl"] == pytest.approx(k3, rel=1e-5)
    assert metrics["losses/entropy"] == pytest.approx((2 + 4 + 6 + 1 + 1 + 1) / 6)
    assert "losses/kl_ref" not in metrics  # nothing to report without a reference policy


def test_gradient_flows_only_through_unclipped_executed_tokens():
    new, old, adv, mask = _inputs()
    loss, _ = GRPOLoss(CLIP_LOW, CLIP_HIGH)(new, old, adv, mask)
    loss.backward()
    grad = new.grad.squeeze(-1)
    # d/d(log pi) of -A * ratio / n_tokens = -A * ratio / 6 where unclipped; 0 where clipped or masked.
    expected = torch.tensor([[0.0, -1.0 * 0.5 / 6, -1.0 * 1.1 / 6, 0.0],
                             [2.0 * 1.5 / 6, 0.0, 2.0 * 1.1 / 6, 0.0]])
    torch.testing.assert_close(grad, expected)


def test_kl_to_reference_is_the_k3_estimator_scaled_by_its_coefficient():
    new, old, adv, mask = _inputs()
    ref = new.detach() + math.log(2.0)  # pi_ref / pi_theta = 2 on every token
    plain, _ = GRPOLoss(CLIP_LOW, CLIP_HIGH)(new, old, adv, mask)
    loss, metrics = GRPOLoss(CLIP_LOW, CLIP_HIGH, kl_coef=0.1)(new, old, adv, mask, ref_log_probs=ref)
    k3 = 2.0 - math.log(2.0) - 1.0
    assert metrics["losses/kl_ref"] == pytest.approx(k3, rel=1e-5)
    assert loss.item() == pytest.approx(plain.item() + 0.1 * k3, rel=1e-5)


def test_identical_policies_give_ratio_one_and_zero_kl():
    lp = torch.log(torch.rand(3, 8, 7))
    loss, metrics = GRPOLoss()(lp, lp.clone(), torch.tensor([1.0, -1.0, 0.0]), torch.ones(3, 8, 7, dtype=torch.bool))
    assert metrics["losses/approx_kl"] == 0.0 and metrics["losses/clipfrac"] == 0.0
    # With ratio 1 the loss is minus the token-mean advantage.
    assert loss.item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("kwargs", [{"clip_low": 0.0}, {"clip_low": 1.0}, {"clip_high": 0.0}, {"kl_coef": -0.1}])
def test_bad_coefficients_are_rejected(kwargs):
    with pytest.raises(ConfigError):
        GRPOLoss(**kwargs)
