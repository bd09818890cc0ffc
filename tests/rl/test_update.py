"""The GRPO update stage: config validation, the executed-action mask, and one real update on
episodes recorded by the real rollout engine (robosuite/lift, a freshly initialised TinyVLA)."""

import copy
import math

import numpy as np
import pytest
import torch

from agentic_vla.envs import EnvConfig
from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.rl.update import GRPOConfig, build_update_batch, grpo_update
from agentic_vla.rollout import Decision, Episode, EpisodeRequest, RolloutEngine
from tasks.update import grpo_update_task

GROUP, GROUPS = 4, 2
# Synthetic dense rewards on episodes without a success: their groups are kept (all_fail_groups="keep").
CONFIG = GRPOConfig(group_size=GROUP, batch_size=GROUP * GROUPS, minibatch_size=8, epochs=2, all_fail_groups="keep")
LOSS_KEYS = ("losses/policy_loss", "losses/clipfrac", "losses/approx_kl", "losses/entropy")


@pytest.fixture(scope="module")
def rollouts():
    """(policy as it was at rollout time, episodes): 2 groups of 4 from two lift initial states."""
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig()).eval()
    requests = [EpisodeRequest("robosuite/lift", init_state_index=g, record=True, tag=g)
                for g in range(GROUPS) for _ in range(GROUP)]
    with RolloutEngine(policy, EnvConfig(max_steps=16), workers=0, temperature=CONFIG.temperature, seed=0) as engine:
        episodes = engine.run(requests)
    return policy, episodes


def _reach_rewards(episodes):
    """A dense stand-in reward from the recorded observations: minus the gripper-cube distance at
    the last decision (the update stage does not care where rewards come from)."""
    return [-float(np.linalg.norm(e.decisions[-1].obs["object_poses"][0, 7:10])) for e in episodes]


def _changed(before, after) -> float:
    return sum((before[k] - v).abs().sum().item() for k, v in after.state_dict().items())


def test_one_real_update_changes_the_policy_and_logs_finite_metrics(rollouts):
    rollout_policy, episodes = rollouts
    policy = copy.deepcopy(rollout_policy)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    assert all(len(e.decisions) == 2 and e.length == 16 for e in episodes)

    result = grpo_update(policy, episodes, _reach_rewards(episodes), [e.request.tag for e in episodes], CONFIG)
    m = result.metrics
    assert _changed(before, policy) > 0
    assert all(math.isfinite(v) for v in m.values()), m
    for key in LOSS_KEYS + ("rollout/reward_mean", "rollout/success_rate", "groups/kept", "update/grad_norm"):
        assert key in m
    assert m["groups/kept"] == GROUPS and m["update/decisions"] == 2 * len(episodes)
    assert m["update/steps"] == CONFIG.epochs * 2  # 16 decisions in minibatches of 8
    # Same weights, temperature and eval mode as the rollout: the first ratio is exactly 1.
    assert m["update/initial_approx_kl"] == pytest.approx(0.0, abs=1e-6)
    assert m["update/tokens"] == 16 * 8 * 7


def test_kl_to_a_reference_is_logged_and_a_signal_free_batch_is_skipped(rollouts):
    rollout_policy, episodes = rollouts
    policy = copy.deepcopy(rollout_policy)
    config = GRPOConfig(group_size=GROUP, batch_size=GROUP * GROUPS, minibatch_size=16, epochs=3, lr=1e-3,
                        all_fail_groups="keep",
                        kl_coef=0.05)
    ids = [e.request.tag for e in episodes]
    m = grpo_update(policy, episodes, _reach_rewards(episodes), ids, config, reference=rollout_policy).metrics
    assert m["losses/kl_ref"] > 0 and math.isfinite(m["losses/kl_ref"])

    # Binary rewards of an untrained policy: every group failed everywhere, nothing to learn.
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    flat = grpo_update_task.fn(policy, episodes, [0.0] * len(episodes), ids, CONFIG,
                               successes=[e.success for e in episodes])
    assert flat["groups/kept"] == 0 and flat["update/steps"] == 0
    assert _changed(before, policy) == 0


def _episode(n_executed: list[int], horizon: int = 8) -> Episode:
    rng = np.random.default_rng(len(n_executed))
    episode = Episode(EpisodeRequest("robosuite/lift", record=True), "lift the cube", ("cube",))
    for n in n_executed:
        obs = {"proprio": rng.normal(size=9).astype(np.float32),
               "object_poses": rng.normal(size=(1, 14)).astype(np.float32)}
        episode.decisions.append(Decision(obs, rng.integers(0, 256, size=(horizon, 7)),
                                          rng.normal(size=(horizon, 7)).astype(np.float32), n))
    return episode


def test_only_executed_chunk_positions_are_credited():
    episodes = [_episode([8, 3]), _episode([8, 8, 1]), _episode([5])]
    batch = build_update_batch(episodes, np.array([0.5, -0.5, 2.0]), np.array([True, True, False]))
    assert len(batch) == 5  # the third episode's group was dropped
    assert batch.mask.sum(dim=1).tolist() == [8, 3, 8, 8, 1]
    assert batch.mask[1].tolist() == [True] * 3 + [False] * 5  # the first n_executed, not any 3
    assert batch.advantages.tolist() == [0.5, 0.5, -0.5, -0.5, -0.5]
    np.testing.assert_array_equal(batch.tokens[4].numpy(), episodes[1].decisions[2].tokens)


def test_unrecorded_episodes_are_a_clear_error():
    with pytest.raises(ValueError, match="record=True"):
        build_update_batch([_episode([])], np.array([1.0]), np.array([True]))


@pytest.mark.parametrize("kwargs, match", [
    ({"batch_size": 30}, "multiple"), ({"group_size": 1}, "at least 2"), ({"temperature": 0.0}, "temperature"),
    ({"clip_low": 1.5}, "clip"), ({"success_bounds": (0.9, 0.1)}, "success_bounds"), ({"epochs": 0}, "epochs"),
])
def test_grpo_config_validates_itself(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        GRPOConfig(**kwargs)


def test_grpo_config_defaults_follow_the_paper_and_simplevla_rl():
    c = GRPOConfig()
    assert (c.group_size, c.batch_size, c.temperature, c.clip_low, c.clip_high, c.kl_coef) == (8, 32, 0.5, 0.2, 0.28, 0.0)
    assert c.n_groups == 4 and c.success_bounds == (0.1, 0.9)


def test_kl_coefficient_without_reference_is_refused(rollouts):
    _, episodes = rollouts
    with pytest.raises(ConfigError, match="reference"):
        grpo_update(copy.deepcopy(rollouts[0]), episodes, _reach_rewards(episodes), [0] * 8,
                    GRPOConfig(group_size=4, batch_size=8, kl_coef=0.1, all_fail_groups="keep"))
