"""SimpleVLA-RL's success-rate filter keeps a group when its rate lies in [0.1, 0.9], bounds
included: tested at exactly 0.1 and 0.9 and just outside, in ``group_advantages`` and through the
update stage with its default bounds."""

import pytest
import torch

from agentic_vla.rl import group_advantages
from agentic_vla.rl.update import GRPOConfig, grpo_update

from grpo_helpers import observation, recorded_episode, sample, tiny_policy


def _group(successes: int, size: int) -> list[bool]:
    return [True] * successes + [False] * (size - successes)


# (successes, group size): the rates 0.1 and 0.9 exactly, then 0.09, 1/11, 0.91 and 10/11.
AT_BOUNDS = [(1, 10), (9, 10), (10, 100), (90, 100)]
OUTSIDE = [(9, 100), (1, 11), (91, 100), (10, 11)]


@pytest.mark.parametrize("successes, size", AT_BOUNDS + OUTSIDE)
def test_the_filter_includes_its_bounds_and_nothing_beyond(successes, size):
    flags = _group(successes, size)
    out = group_advantages([float(s) for s in flags], [0] * size, successes=flags)
    rate = successes / size
    assert out.groups[0].success_rate == pytest.approx(rate)
    kept = (successes, size) in AT_BOUNDS
    assert out.keep.all() == kept and out.keep.any() == kept
    assert out.groups[0].reason == ("kept" if kept else "success rate outside [0.1, 0.9]")
    if kept:  # a kept group's successes carry the positive advantage
        assert (out.advantages[:successes] > 0).all() and (out.advantages[successes:] < 0).all()


def test_the_update_stage_applies_the_inclusive_default_bounds():
    """Four groups at 0.1, 0.9, 1/11 and 10/11 through ``grpo_update`` with GRPOConfig's defaults:
    only the first two are learnt from."""
    policy = tiny_policy(seed=0, chunk_size=1)
    generator = torch.Generator().manual_seed(0)
    episodes, successes, groups = [], [], []
    for group, (n_success, size) in enumerate([(1, 10), (9, 10), (1, 11), (10, 11)]):
        obs = observation(0.05 * group)
        tokens, log_probs = sample(policy, [obs] * size, GRPOConfig().temperature, generator)
        for flag, t, lp in zip(_group(n_success, size), tokens, log_probs):
            episodes.append(recorded_episode(obs, t, lp, flag, tag=group))
            successes.append(flag)
            groups.append(group)
    config = GRPOConfig(group_size=2, batch_size=42, minibatch_size=64, epochs=1)
    assert config.success_bounds == (0.1, 0.9)
    result = grpo_update(policy, episodes, [float(s) for s in successes], groups, config, successes=successes)
    assert [g.kept for g in result.groups] == [True, True, False, False]
    assert result.metrics["groups/kept"] == 2 and result.metrics["update/decisions"] == 20
