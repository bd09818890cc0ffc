"""The GRPO recipe's mechanics beyond SimpleVLA-RL (issue #15): the advantage std floor, the success
term of the dense rewards, equal episode weights in the loss, the target-KL stop and near-equal
minibatches. Each test pins a mechanic on the real update with a tiny real TinyVLA, not a learning
speed, and each has a control (the old setting) under which its assertion would not hold."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from agentic_vla.critics import ProgressTrace
from agentic_vla.errors import ConfigError
from agentic_vla.rl import GRPOLoss, adv_token_net, episode_weights, group_advantages, minibatches
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.rewards import REWARD_KINDS, RewardConfig, ars_reward, compute_rewards
from agentic_vla.rl.update import GRPOConfig, grpo_update
from agentic_vla.rollout import Decision, Episode, EpisodeRequest
from agentic_vla.subgoals import SubGoal

from grpo_helpers import INSTRUCTION, OBJECTS, observation, sample, tiny_policy

torch.set_num_threads(1)
TEMPERATURE = 1.2
# Four rollouts from one state whose dense rewards differ by a centimetre at most, next to a
# success-vs-failure group.
MILLIMETRE = [0.80, 0.79, 0.79, 0.78]
CONTRAST = [1.0, 0.0, 1.0, 0.0]


def _episode(policy, n_decisions: int, *, success: bool = False, tag=None, seed: int = 0) -> Episode:
    """An episode of ``n_decisions`` recorded decisions sampled from ``policy``, every action executed."""
    rng = np.random.default_rng(seed)
    observations = [observation(*rng.uniform(-0.2, 0.2, size=2)) for _ in range(n_decisions)]
    tokens, log_probs = sample(policy, observations, TEMPERATURE, torch.Generator().manual_seed(seed))
    episode = Episode(EpisodeRequest("synthetic/recipe", record=True, tag=tag), INSTRUCTION, OBJECTS,
                      success=success, length=n_decisions * tokens.shape[1])
    for obs, t, lp in zip(observations, tokens, log_probs):
        episode.decisions.append(Decision(obs, t.numpy().astype(np.int64), lp.numpy().astype(np.float32),
                                          n_executed=tokens.shape[1]))
    return episode


def _config(**kwargs) -> GRPOConfig:
    # The synthetic episodes carry dense rewards and no success: keep their groups unless a test drops them.
    return GRPOConfig(**{"temperature": TEMPERATURE, "all_fail_groups": "keep", **kwargs})


# ---------------------------------------------------------------------- 1. advantage std floor
def test_the_std_floor_shrinks_a_millimetre_group_and_keeps_a_real_contrast():
    ids = [0] * 4 + [1] * 4
    floored = group_advantages(MILLIMETRE + CONTRAST, ids, std_floor=0.1)
    plain = group_advantages(MILLIMETRE + CONTRAST, ids, std_floor=0.0)
    assert floored.keep.all()  # the floor scales, it does not drop
    assert np.abs(floored.advantages[:4]).max() <= 0.15
    assert np.abs(plain.advantages[:4]).max() > 1.0  # plain GRPO: millimetres become a full contrast
    np.testing.assert_allclose(np.abs(floored.advantages[4:]), 0.866, atol=1e-3)  # std 0.577 > floor
    np.testing.assert_allclose(floored.advantages[4:], plain.advantages[4:])
    assert floored.groups[0].reward_std == pytest.approx(np.std(MILLIMETRE, ddof=1))  # the true std is reported
    # Groups without any variance are still dropped, floor or not.
    assert not group_advantages([0.5] * 4, [0] * 4, std_floor=0.1).keep.any()


def test_dropping_all_fail_groups_leaves_dense_rewards_only_where_a_group_succeeded():
    """Dense rewards rank an all-fail group (ARS's point); "drop" removes it, as binary GRPO's filter would."""
    ids = [0] * 4 + [1] * 4
    outcomes = [False] * 4 + [True, False, True, False]
    kept = group_advantages(MILLIMETRE + CONTRAST, ids, std_floor=0.1)
    dropped = group_advantages(MILLIMETRE + CONTRAST, ids, std_floor=0.1, all_fail=outcomes)
    assert kept.keep.all()
    assert not dropped.keep[:4].any() and dropped.groups[0].reason == "no success in the group"
    np.testing.assert_allclose(dropped.advantages[4:], kept.advantages[4:])
    policy = tiny_policy(1)
    episodes = [_episode(policy, 2, tag=g, success=o, seed=i) for i, (g, o) in enumerate(zip(ids, outcomes))]
    for switch, n_kept in (("keep", 2), ("drop", 1)):
        m = grpo_update(tiny_policy(1), episodes, MILLIMETRE + CONTRAST, ids,
                        _config(group_size=4, batch_size=8, epochs=1, all_fail_groups=switch)).metrics
        assert m["groups/kept"] == n_kept


def test_the_update_scales_its_gradient_by_the_floored_advantages():
    """Same batch, one step at ratio 1: the gradient is linear in the advantages, so its norm
    shrinks by std / floor when the floor applies."""
    policy = tiny_policy(1)
    episodes = [_episode(policy, 2, tag=0, seed=s) for s in range(4)]
    norms = {}
    for floor in (0.0, 0.1):
        m = grpo_update(tiny_policy(1), episodes, MILLIMETRE, [0] * 4,
                        _config(group_size=4, batch_size=4, epochs=1, adv_std_floor=floor)).metrics
        norms[floor] = m["update/grad_norm"]
        assert m["groups/std_floored"] == float(floor > 0)
    std = float(np.std(MILLIMETRE, ddof=1))
    assert norms[0.1] / norms[0.0] == pytest.approx(std / 0.1, rel=1e-3)


# ---------------------------------------------------------------------- 2. success term
SUBGOALS = (SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"))


def _trace(peak: float, start: float = 0.1) -> ProgressTrace:
    trace = ProgressTrace(SUBGOALS, "test")
    trace.record(0, np.full(2, start))
    trace.record(16, np.full(2, peak))
    return trace


@pytest.mark.parametrize("kind", [k for k in REWARD_KINDS if k != "binary"])
def test_the_success_term_is_added_once_to_every_dense_kind(kind):
    successes, traces = [True, False], [_trace(0.3), _trace(0.9)]
    tracker = CapabilityTracker(SUBGOALS)
    kwargs = {"iteration": 0, "total_iterations": 4} if kind == "fixed_schedule" else {}
    with_term = compute_rewards(successes, traces, RewardConfig(kind, success_coef=2.5), tracker, **kwargs)
    without = compute_rewards(successes, traces, RewardConfig(kind, success_coef=0.0), tracker, **kwargs)
    np.testing.assert_allclose(without.rewards, with_term.dense_rewards)
    np.testing.assert_allclose(with_term.rewards - with_term.dense_rewards, [2.5, 0.0])


def test_a_success_outranks_every_failure_with_the_success_term():
    tracker = CapabilityTracker(SUBGOALS)  # c = 0: w = [1, 1], the paper's R = sum_k Delta_k
    successes = [True, False, False]
    # A critic that under-rates the success (0.1 -> 0.3, R_dense 0.4) and over-rates two failures
    # (R_dense 1.2 and 0.8): within success_coef = 1 of the success, so the term turns the order.
    traces = [_trace(0.3), _trace(0.7), _trace(0.5)]
    paper = compute_rewards(successes, traces, RewardConfig("ars", success_coef=0.0), tracker)
    recipe = compute_rewards(successes, traces, RewardConfig("ars"), tracker)
    assert paper.rewards[0] < paper.rewards[1]  # without the term the failure ranks first
    assert recipe.rewards[0] > recipe.rewards[1:].max()
    assert recipe.dense_rewards[1] == pytest.approx(ars_reward(np.full(2, 0.6), tracker.weights))
    # With weights summing to 1 a success with no progress still beats a failure at full progress.
    uniform = compute_rewards([True, False], [_trace(0.1), _trace(1.0)], RewardConfig("uniform"))
    assert uniform.rewards[0] > uniform.rewards[1]
    # The binary reward has no dense part and no term added.
    np.testing.assert_array_equal(compute_rewards([True, False], None, RewardConfig("binary", success_coef=3.0))
                                  .rewards, [1.0, 0.0])


# ---------------------------------------------------------------------- 3. equal episode weights
def test_episode_weights_give_every_episode_the_same_total():
    ids = torch.tensor([0, 0, 0, 1] + [2] * 30)
    tokens = torch.tensor([14, 14, 7, 14] + [14] * 30)
    w = episode_weights(ids, tokens)
    totals = torch.zeros(3, dtype=torch.float64).index_add_(0, ids, (w * tokens).double())
    torch.testing.assert_close(totals, torch.ones(3, dtype=torch.float64))
    assert adv_token_net(torch.tensor([1.0, -1.0]), torch.tensor([3, 30])) == pytest.approx(-27 / 33)


def test_the_weighted_loss_is_the_weighted_token_mean():
    log_probs = torch.log(torch.tensor([[[1.1], [1.1]], [[0.9], [0.9]]]))  # (2, 2, 1), old log-probs 0
    adv, mask, weights = torch.tensor([1.0, -1.0]), torch.ones(2, 2, dtype=torch.bool), torch.tensor([3.0, 1.0])
    loss, _ = GRPOLoss()(log_probs, torch.zeros_like(log_probs), adv, mask, weights=weights)
    assert loss.item() == pytest.approx((3 * 2 * -1.1 + 1 * 2 * 0.9) / 8, rel=1e-6)
    token, _ = GRPOLoss()(log_probs, torch.zeros_like(log_probs), adv, mask)
    assert token.item() == pytest.approx((2 * -1.1 + 2 * 0.9) / 4, rel=1e-6)


@pytest.mark.parametrize("aggregation", ["episode", "token"])
def test_a_short_success_and_a_long_failure_weigh_the_same_per_episode(aggregation):
    """A 3-decision success and a 30-decision failure (A = +-0.707). At ratio 1 the loss is minus
    the weighted mean advantage: 0 when each episode weighs the same, (30 - 3) / 33 * 0.707 when
    each token does."""
    policy = tiny_policy(2)
    episodes = [_episode(policy, 3, success=True, tag=0, seed=1), _episode(policy, 30, tag=0, seed=2)]
    m = grpo_update(policy, episodes, [1.0, 0.0], [0, 0],
                    _config(group_size=2, batch_size=2, epochs=1, minibatch_size=64,
                            loss_aggregation=aggregation)).metrics
    a = 1 / math.sqrt(2)
    assert m["losses/adv_token_net"] == pytest.approx(-27 / 33, rel=1e-4)  # the imbalance, either way
    expected = 0.0 if aggregation == "episode" else 27 / 33 * a
    assert m["losses/policy_loss"] == pytest.approx(expected, abs=1e-5)


# ---------------------------------------------------------------------- 4. KL stop and minibatches
def _kl_batch():
    """Two groups of four 4-decision episodes: 32 decisions, 4 minibatches of 8 per epoch."""
    policy = tiny_policy(4, chunk_size=4)
    rewards = [1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]
    groups = [0] * 4 + [1] * 4
    return policy, [_episode(policy, 4, tag=g, seed=10 + i) for i, g in enumerate(groups)], rewards, groups


@pytest.mark.parametrize("lr, target_kl, stops", [(0.5, 0.02, True), (1e-7, 0.02, False), (0.5, None, False)])
def test_the_update_stops_once_a_minibatch_exceeds_target_kl(lr, target_kl, stops):
    policy, episodes, rewards, groups = _kl_batch()
    config = _config(group_size=4, batch_size=8, epochs=4, minibatch_size=8, lr=lr, target_kl=target_kl)
    m = grpo_update(policy, episodes, rewards, groups, config).metrics
    assert m["update/decisions"] == 32
    assert m["update/early_stopped"] == float(stops)
    if stops:
        # The first minibatch measures the rollout policy (KL 0) and steps; the second sees the
        # jump, still steps (CleanRL checks after the step), and ends the update.
        assert m["update/steps"] == 2 < 16
    else:
        assert m["update/steps"] == 16


@pytest.mark.parametrize("n, size, expected", [(269, 128, [90, 90, 89]), (256, 128, [128, 128]),
                                               (13, 128, [13]), (130, 64, [44, 43, 43])])
def test_minibatches_are_near_equal_and_cover_the_epoch(n, size, expected):
    order = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    parts = minibatches(order, size)
    assert [len(p) for p in parts] == expected
    torch.testing.assert_close(torch.cat(parts), order)


def test_the_update_steps_on_near_equal_minibatches():
    """269 decisions in minibatches of at most 128: every epoch steps on 90, 90 and 89, not on 128,
    128 and a remainder of 13."""
    policy = tiny_policy(5)
    lengths = [67, 67, 67, 68]
    episodes = [_episode(policy, n, tag=0, seed=20 + i) for i, n in enumerate(lengths)]
    sizes = []
    log_prob = policy.log_prob

    def spy(inputs, tokens, temperature):
        sizes.append(len(tokens))
        return log_prob(inputs, tokens, temperature)

    policy.log_prob = spy
    m = grpo_update(policy, episodes, [1.0, 0.0, 0.5, 0.2], [0] * 4,
                    _config(group_size=4, batch_size=4, epochs=2, minibatch_size=128, target_kl=None)).metrics
    assert m["update/decisions"] == 269 and m["update/steps"] == 6
    assert sizes == [90, 90, 89] * 2


# ---------------------------------------------------------------------- configs
def test_recipe_defaults_and_the_old_behaviour_stays_reachable():
    c = GRPOConfig()
    assert (c.adv_std_floor, c.loss_aggregation, c.target_kl, c.all_fail_groups) == (0.1, "episode", 0.02, "drop")
    assert RewardConfig().success_coef == 1.0
    old = GRPOConfig(adv_std_floor=0, loss_aggregation="token", target_kl=None, all_fail_groups="keep")
    assert (old.adv_std_floor, old.loss_aggregation, old.target_kl, old.all_fail_groups) == (0, "token", None, "keep")
    assert RewardConfig(success_coef=0).success_coef == 0


@pytest.mark.parametrize("config", [GRPOConfig(adv_std_floor=0.05, loss_aggregation="token", target_kl=None),
                                    RewardConfig(kind="progress", success_coef=0.5)])
def test_recipe_fields_round_trip_through_json(config):
    again = type(config)(**json.loads(json.dumps(dataclasses.asdict(config))))
    assert again == config


@pytest.mark.parametrize("kwargs, match", [
    ({"adv_std_floor": -0.1}, "adv_std_floor must be a finite number >= 0"),
    ({"adv_std_floor": float("inf")}, "adv_std_floor"),
    ({"adv_std_floor": "0.1"}, "adv_std_floor"),
    ({"loss_aggregation": "mean"}, "loss_aggregation must be one of 'episode', 'token'"),
    ({"target_kl": 0.0}, "target_kl must be a positive number, or None"),
    ({"target_kl": -1.0}, "target_kl"),
    ({"target_kl": True}, "target_kl"),
    ({"all_fail_groups": "skip"}, "all_fail_groups must be one of 'keep', 'drop'"),
])
def test_grpo_recipe_options_validate_themselves(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        GRPOConfig(**kwargs)


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf"), True, "1"])
def test_success_coef_validates_itself(value):
    with pytest.raises(ConfigError, match="RewardConfig.success_coef must be a finite number >= 0"):
        RewardConfig(success_coef=value)
