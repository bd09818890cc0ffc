"""The direction of a GRPO update: on a fixed batch, the real update (advantages, clipped loss,
AdamW step in ``agentic_vla.rl.update.grpo_update``) makes positive-advantage tokens more likely and
negative-advantage tokens less likely. Any sign turned around in that chain (advantage, ratio,
objective, what the update hands to the loss) reverses both."""

import numpy as np
import pytest
import torch

from agentic_vla.rl.update import GRPOConfig, grpo_update

from grpo_helpers import inputs, observation, recorded_episode, sample, tiny_policy

TEMPERATURE = GRPOConfig().temperature  # the default rollout temperature, at which the update must recompute log-probs
# Two groups of four; within each, two rewarded and two not: advantages of +-0.866, opposite in
# position between the groups so that neither position nor group decides the sign.
REWARDS = [1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]
GROUPS = [0, 0, 0, 0, 1, 1, 1, 1]


def _batch(seed: int = 3):
    policy = tiny_policy(seed, chunk_size=4)
    rng = np.random.default_rng(seed)
    observations = [observation(*rng.uniform(-0.2, 0.2, size=2)) for _ in REWARDS]
    tokens, log_probs = sample(policy, observations, TEMPERATURE, torch.Generator().manual_seed(seed))
    episodes = [recorded_episode(o, t, lp, tag=g) for o, t, lp, g in zip(observations, tokens, log_probs, GROUPS)]
    return policy, episodes, inputs(observations), tokens


def _log_probs(policy, batch, tokens) -> torch.Tensor:
    with torch.no_grad():
        return policy.log_prob(batch, tokens, TEMPERATURE)  # (8, H, 7)


# One step (ratio exactly 1), and four epochs at a step size that takes a third of the tokens past
# the clip bounds, so that the ratio and the clipped objective are in play too (target_kl off: it
# would stop those epochs before the clip is reached).
@pytest.mark.parametrize("epochs, lr", [(1, 1e-3), (4, 1e-2)])
def test_an_update_raises_positive_and_lowers_negative_advantage_tokens(epochs, lr):
    policy, episodes, batch, tokens = _batch()
    before = _log_probs(policy, batch, tokens)
    config = GRPOConfig(group_size=4, batch_size=8, epochs=epochs, minibatch_size=64, lr=lr, all_fail_groups="keep",
                        temperature=TEMPERATURE, target_kl=None)
    metrics = grpo_update(policy, episodes, REWARDS, GROUPS, config).metrics
    assert metrics["groups/kept"] == 2 and metrics["update/steps"] == epochs
    assert metrics["update/initial_approx_kl"] == pytest.approx(0.0, abs=1e-6)  # the ratio starts at 1
    assert (metrics["losses/clipfrac"] > 0.1) == (epochs > 1)

    change = _log_probs(policy, batch, tokens) - before
    positive = torch.tensor(REWARDS) > 0.5
    # Token means over each side: a shared network moves single tokens both ways, the sides not.
    up, down = change[positive].mean().item(), change[~positive].mean().item()
    assert up > 2e-3, (up, down)
    assert down < -2e-3, (up, down)
    # The chunk log-probability of most rewarded decisions rises, of most unrewarded falls.
    per_decision = change.sum(dim=(1, 2))
    assert (per_decision[positive] > 0).sum() >= 3 and (per_decision[~positive] < 0).sum() >= 3, per_decision


def test_a_larger_advantage_moves_its_tokens_further():
    """Graded rewards in one group: the ranking of the change in log-probability follows the
    ranking of the rewards at both ends."""
    policy, episodes, batch, tokens = _batch(seed=5)
    rewards = [0.0, 0.3, 0.6, 1.0, 0.0, 0.3, 0.6, 1.0]
    before = _log_probs(policy, batch, tokens)
    config = GRPOConfig(group_size=4, batch_size=8, epochs=1, minibatch_size=64, lr=1e-3, temperature=TEMPERATURE,
                        all_fail_groups="keep")
    grpo_update(policy, episodes, rewards, GROUPS, config)
    change = (_log_probs(policy, batch, tokens) - before).mean(dim=(1, 2)).view(2, 4).mean(dim=0)
    # Per reward level (averaged over the two groups): the best rises most, the worst falls most.
    assert change[3] > change[1] and change[3] > 0, change
    assert change[0] < change[2] and change[0] < 0, change
