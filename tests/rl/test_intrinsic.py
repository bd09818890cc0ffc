"""RND and ICM bonuses on synthetic low-dim episodes: novelty, a falling forward loss, checkpoints."""

import numpy as np
import pytest
import torch

from agentic_vla.errors import ConfigError
from agentic_vla.rl.intrinsic import ICMBonus, IntrinsicConfig, RNDBonus, make_intrinsic, observation_features
from agentic_vla.rollout import Decision, Episode, EpisodeRequest
from tasks.intrinsic import CHECKPOINT_FILE, intrinsic_rewards, load_intrinsic

torch.set_num_threads(1)


def _episode(rng, centre, steps=12, drift=0.02) -> Episode:
    """A walk of the gripper and one object around ``centre``; tokens encode the step taken."""
    episode = Episode(EpisodeRequest("robosuite/lift", 0, record=True), "lift the cube", ("cube",))
    position = np.asarray(centre, dtype=np.float32) + rng.normal(0, 0.01, 3).astype(np.float32)
    for _ in range(steps):
        step = rng.uniform(-1, 1, 3).astype(np.float32)
        proprio = np.concatenate([position, [0, 0, 0, 1], [0.04, -0.04]]).astype(np.float32)
        cube = np.concatenate([position + 0.1, [0, 0, 0, 1], [0.1, 0.1, 0.1], [0, 0, 0, 1]]).astype(np.float32)
        tokens = np.tile(np.clip(((np.r_[step, 0, 0, 0, -1] + 1) * 128).astype(np.int64), 0, 255), (4, 1))
        episode.decisions.append(Decision({"proprio": proprio, "object_poses": cube[None]}, tokens,
                                          np.zeros((4, 7), np.float32), n_executed=4))
        position = position + drift * step
    return episode


def test_features_are_proprio_then_object_poses():
    rng = np.random.default_rng(0)
    decision = _episode(rng, [0, 0, 1]).decisions[0]
    features = observation_features(decision.obs)
    assert features.shape == (9 + 14,) and np.array_equal(features[:9], decision.obs["proprio"])


def test_rnd_bonus_is_larger_on_novel_observations():
    rng = np.random.default_rng(0)
    rnd = RNDBonus(IntrinsicConfig("rnd", seed=0))
    seen = [_episode(rng, [0.0, 0.0, 1.0]) for _ in range(8)]
    for k in range(30):
        metrics = rnd.update(seen, seed=k)
    assert metrics["intrinsic/rnd_samples"] == 8 * 12
    familiar = rnd.bonus([_episode(rng, [0.0, 0.0, 1.0]) for _ in range(4)])
    novel = rnd.bonus([_episode(rng, [0.3, -0.3, 1.2]) for _ in range(4)])
    assert familiar.shape == (4,) and novel.min() > 3 * familiar.max()


def test_icm_forward_loss_falls_on_a_fixed_transition_set():
    rng = np.random.default_rng(1)
    icm = ICMBonus(IntrinsicConfig("icm", seed=0))
    transitions = [_episode(rng, [0.0, 0.0, 1.0], drift=0.05) for _ in range(6)]
    icm.update(transitions, seed=0)  # sets the feature statistics the losses are measured under
    before = icm.forward_loss(transitions)
    # The loss is measured in the learned feature space, which the inverse loss moves too: it may
    # rise first while the encoder spreads the features out, then falls as the forward model fits.
    losses = [icm.update(transitions, seed=k)["intrinsic/icm_forward_loss"] for k in range(1, 61)]
    assert icm.forward_loss(transitions) < 0.3 * before
    assert np.mean(losses[-5:]) < 0.3 * max(losses)
    assert "intrinsic/icm_inverse_loss" in icm.update(transitions)
    # One bonus per episode; an episode of a single decision has no transition and no bonus.
    bonus = icm.bonus(transitions[:2] + [_episode(rng, [0, 0, 1], steps=1)])
    assert bonus.shape == (3,) and bonus[2] == 0.0 and bonus[:2].min() > 0


@pytest.mark.parametrize("kind", ["rnd", "icm"])
def test_state_round_trips_through_safetensors(kind, tmp_path):
    rng = np.random.default_rng(2)
    episodes = [_episode(rng, [0, 0, 1]) for _ in range(4)]
    module = make_intrinsic(IntrinsicConfig(kind, seed=3))
    assert module.save(tmp_path / "never.safetensors") is None  # nothing to save before the first batch
    module.update(episodes, seed=0)
    module.save(tmp_path / CHECKPOINT_FILE)
    restored = load_intrinsic(IntrinsicConfig(kind, seed=99), tmp_path)  # the file's weights win over the seed
    np.testing.assert_array_equal(module.bonus(episodes), restored.bonus(episodes))
    # Both carry on identically: the Adam state and the statistics came back too.
    a, b = module.update(episodes, seed=5), restored.update(episodes, seed=5)
    assert a == b
    with pytest.raises(ValueError, match="not 'rnd'" if kind == "icm" else "not 'icm'"):
        make_intrinsic(IntrinsicConfig("rnd" if kind == "icm" else "icm")).load(tmp_path / CHECKPOINT_FILE)
    (tmp_path / "broken.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="cannot read"):
        make_intrinsic(IntrinsicConfig(kind)).load(tmp_path / "broken.safetensors")


def test_rewards_add_the_scaled_bonus_and_configs_validate():
    rng = np.random.default_rng(3)
    episodes = [_episode(rng, [0, 0, 1]) for _ in range(4)]
    module = make_intrinsic(IntrinsicConfig("rnd"))
    expected = module.bonus(episodes)  # bonus is read before the update trains on the episodes
    result = intrinsic_rewards(module, episodes, [0.0, 1.0, 0.5, 0.0], coef=0.5)
    np.testing.assert_allclose(result.bonus, expected)
    np.testing.assert_allclose(result.rewards, np.array([0.0, 1.0, 0.5, 0.0]) + 0.5 * expected)
    assert result.metrics["rollout/extrinsic_reward_mean"] == pytest.approx(0.375)
    assert make_intrinsic(IntrinsicConfig("none")) is None
    with pytest.raises(ConfigError, match="IntrinsicConfig.kind"):
        IntrinsicConfig("count")
    with pytest.raises(ValueError, match="record=True"):
        module.bonus([Episode(EpisodeRequest("robosuite/lift"), "lift the cube", ("cube",))])


def test_tokens_decode_with_the_policys_fitted_action_bounds():
    from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
    from agentic_vla.policy.normalize import action_bounds
    from agentic_vla.rl.intrinsic import chunk_actions
    from tasks.intrinsic import intrinsic_config

    bounds = action_bounds(np.array([[-0.2, 0, 0, -0.1, 0, -0.3, -1], [0.6, 1, 1, 0.1, 0.2, 0.3, 1]]), "min_max")
    policy = TinyVLAPolicy(TinyVLAConfig(action_normalization="min_max", norm_stats={"action": bounds}))
    config = intrinsic_config("rnd", policy)
    assert config.action_low == pytest.approx(bounds["low"]) and config.action_high == pytest.approx(bounds["high"])
    tokens = np.full((8, 7), 255)
    episode = Episode(EpisodeRequest(task_name="t", subgoals=[]), "i", [])
    episode.decisions.append(Decision(obs={}, tokens=tokens, log_probs=np.zeros((8, 7)), n_executed=8))
    decoded = chunk_actions(episode, make_intrinsic(config).tokenizer)[0]
    assert np.allclose(decoded, policy.tokenizer.decode(torch.from_numpy(tokens))[0].numpy())
    assert decoded[5] == pytest.approx(0.3 - 0.6 / 512, abs=1e-6)  # not the default range's 1 - 1/256
    with pytest.raises(ConfigError, match="action_low/action_high"):
        IntrinsicConfig(action_low=[0.0] * 7, action_high=[0.0] * 7)


def test_tokens_of_an_openvla_layout_decode_with_its_own_table():
    from types import SimpleNamespace

    from agentic_vla.policy.hf.modeling_hf_vla import OpenVLAActionTokenizer
    from agentic_vla.rl.intrinsic import chunk_actions
    from tasks.intrinsic import intrinsic_config

    # OpenVLA's bins: 255 centres over [-1, 1], un-normalised with q01/q99, the gripper passed through
    tokenizer = OpenVLAActionTokenizer(256, [-0.5] * 6 + [0.0], [0.5] * 6 + [1.0], mask=[True] * 6 + [False])
    policy = SimpleNamespace(tokenizer=tokenizer, config=SimpleNamespace(n_action_bins=256, action_dim=7))
    config = intrinsic_config("icm", policy)
    assert np.asarray(config.action_centres).shape == (7, 256)
    tokens = np.tile(np.array([0, 40, 128, 200, 254, 255, 3]), (8, 1))
    episode = Episode(EpisodeRequest(task_name="t", subgoals=[]), "i", [])
    episode.decisions.append(Decision(obs={}, tokens=tokens, log_probs=np.zeros((8, 7)), n_executed=8))
    decoded = chunk_actions(episode, make_intrinsic(config).tokenizer)[0]
    assert np.allclose(decoded, tokenizer.decode(torch.from_numpy(tokens))[0].numpy(), atol=1e-6)
    with pytest.raises(ConfigError, match="action_centres"):
        IntrinsicConfig(action_centres=[[0.0] * 255] * 7)
