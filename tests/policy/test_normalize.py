import json

import numpy as np
import pytest
import torch

from agentic_vla.errors import ConfigError
from agentic_vla.policy import ActionTokenizer, TinyVLAConfig, TinyVLAPolicy
from agentic_vla.policy.normalize import MIN_ACTION_RANGE, MIN_STD, action_bounds, fit_norm_stats, state_stats
from agentic_vla.policy.training import TrainConfig, build_chunk_dataset, train_supervised

from policy_helpers import reach_demo

BOTH = {"action_normalization": "min_max", "state_normalization": "mean_std"}


def test_action_bounds_are_the_demos_range_inside_the_controller_limits():
    actions = np.array([[-0.2, 0.0, 1.5, 0.3], [0.1, 0.0, 0.5, -0.3], [0.4, 0.0, -2.0, 0.0]])
    bounds = action_bounds(actions, "min_max")
    assert np.allclose(bounds["low"], [-0.2, -MIN_ACTION_RANGE / 2, -1.0, -0.3])
    assert np.allclose(bounds["high"], [0.4, MIN_ACTION_RANGE / 2, 1.0, 0.3])  # the constant column widened
    many = np.random.default_rng(0).uniform(-0.5, 0.5, size=(10000, 2))
    q = action_bounds(many, "q01_q99")
    assert np.allclose(q["low"], -0.49, atol=0.01) and np.allclose(q["high"], 0.49, atol=0.01)
    with pytest.raises(ConfigError, match="min_max"):
        action_bounds(many, "zscore")


def test_per_dimension_bins_cover_each_dimension_and_round_trip_within_half_a_bin():
    low, high = [-0.3, -1.0, 0.0], [0.3, 1.0, 0.01]
    tok = ActionTokenizer(256, low, high)
    rng = np.random.default_rng(0)
    values = torch.from_numpy(rng.uniform(low, high, size=(4000, 3))).float()
    tokens = tok.encode(values)
    assert tokens.min() == 0 and tokens.max() == 255
    assert bool(((tok.decode(tokens) - values).abs() <= tok.bin_width / 2 + 1e-6).all())
    # outside its bounds a dimension is clipped to its own outermost bins
    assert tok.encode(torch.tensor([[1.0, 5.0, -1.0]])).tolist() == [[255, 255, 0]]
    assert float(tok.bin_width[0]) == pytest.approx(0.6 / 256)  # 8x finer than [-1, 1]'s
    with pytest.raises(ValueError, match="high > low"):
        ActionTokenizer(256, [0.0, 0.0], [1.0, 0.0])


def test_state_stats_pool_the_objects_and_floor_a_still_dimension():
    proprio = [np.zeros((4, 9)), np.ones((2, 9))]
    poses = [np.zeros((4, 2, 14)), np.full((2, 2, 14), 3.0)]
    stats = state_stats(proprio, poses)
    assert stats["eef_pos"]["mean"] == pytest.approx([1 / 3] * 3)
    assert stats["object_pos"]["mean"] == pytest.approx([1.0] * 3)  # 12 object rows: 8 at 0, 4 at 3
    still = state_stats([np.zeros((3, 9))], [np.zeros((3, 1, 14))])
    assert still["fingers"]["std"] == [MIN_STD, MIN_STD]


def test_config_refuses_unknown_modes_and_malformed_stats_with_what_to_change():
    with pytest.raises(ConfigError, match="action_normalization must be one of"):
        TinyVLAConfig(action_normalization="minmax")
    with pytest.raises(ConfigError, match=r"\['action'\]\['low'\] must be 7 finite numbers"):
        TinyVLAConfig(action_normalization="min_max", norm_stats={"action": {"low": [0.0] * 6, "high": [1.0] * 7}})
    with pytest.raises(ConfigError, match="no 'state' entry"):
        TinyVLAConfig(state_normalization="mean_std", norm_stats={})
    for hostile in ([1, 2], {"action": [0.0] * 7}, {"action": {"low": ["x"] * 7, "high": [1.0] * 7}},
                    {"action": {"low": [float("nan")] * 7, "high": [1.0] * 7}}):
        with pytest.raises(ConfigError, match="norm_stats"):
            TinyVLAConfig(action_normalization="min_max", norm_stats=hostile)
    with pytest.raises(ConfigError, match=r"norm_stats\['state'\] must be a mapping"):
        TinyVLAConfig(state_normalization="mean_std", norm_stats={"state": "eef"})
    stats = fit_norm_stats([reach_demo(np.random.default_rng(0))], "none", "mean_std")
    stats["state"]["fingers"]["std"] = [0.0, 1.0]
    with pytest.raises(ConfigError, match="must be positive"):
        TinyVLAConfig(state_normalization="mean_std", norm_stats=stats)


def test_an_unfitted_normalised_policy_refuses_to_act(batch):
    policy = TinyVLAPolicy(TinyVLAConfig(**BOTH))
    with pytest.raises(ConfigError, match="norm_stats has not been fitted"):
        policy(batch)


def test_training_fits_the_stats_on_its_demos_and_fine_tuning_keeps_them(tmp_path):
    rng = np.random.default_rng(0)
    demos = [reach_demo(rng) for _ in range(4)]
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig(**BOTH))
    train_supervised(policy, demos, TrainConfig(steps=4, batch_size=8, log_every=2), progress=False)
    fitted = policy.config.norm_stats
    actions = np.concatenate([d.actions for d in demos])
    moving = [0, 1, 2, 6]  # the toy reach never turns the wrist: dims 3-5 are widened constants
    assert np.allclose(np.array(fitted["action"]["low"])[moving], actions.min(0)[moving], atol=1e-6)
    # the demos' targets now use the whole range of every dimension that moves
    data = build_chunk_dataset(demos, policy.config.chunk_size, policy.tokenizer)
    assert int(data.targets[..., 0].min()) == 0 and int(data.targets[..., 0].max()) == 255
    # at the demos' mean position the hand's position features are zero
    mean = torch.tensor(fitted["state"]["eef_pos"]["mean"], dtype=torch.float32)
    features = policy._proprio_features(torch.cat([mean, torch.tensor([0, 0, 0, 1.0, 0.039, 0.039])]).unsqueeze(0))
    assert torch.allclose(features[0, :3], torch.zeros(3), atol=1e-5)

    other = [reach_demo(np.random.default_rng(5), T=12)]
    train_supervised(policy, other, TrainConfig(steps=2, batch_size=8, log_every=1), progress=False)
    assert policy.config.norm_stats is fitted  # a fine-tuning run keeps its base's statistics

    policy.save(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["norm_stats"] == fitted
    loaded = TinyVLAPolicy.load(tmp_path)
    data = build_chunk_dataset(demos[:1], policy.config.chunk_size, loaded.tokenizer)
    with torch.no_grad():
        assert torch.equal(loaded(data.inputs), policy(data.inputs))
        assert torch.equal(loaded.act(data.inputs, greedy=True).actions, policy.act(data.inputs, greedy=True).actions)


def test_decoded_actions_follow_the_fitted_bounds_not_the_default_range():
    demos = [reach_demo(np.random.default_rng(2))]
    policy = TinyVLAPolicy(TinyVLAConfig(action_normalization="min_max"))
    policy.fit_normalization(demos)
    low = torch.tensor(policy.config.norm_stats["action"]["low"])
    high = torch.tensor(policy.config.norm_stats["action"]["high"])
    actions = policy.tokenizer.decode(torch.tensor([[0] * 7, [255] * 7]))
    assert bool((actions[0] > low).all() and (actions[0] < low + (high - low) / 128).all())
    assert bool((actions[1] < high).all() and (actions[1] > high - (high - low) / 128).all())


def test_the_tokenizer_follows_a_config_field_set_in_place():
    """The normalisers are rebuilt from the fields they read, not from the config object's
    identity: a field set on the config in place takes effect at the next call."""
    policy = TinyVLAPolicy(TinyVLAConfig())
    assert float(policy.tokenizer.low) == -1.0
    policy.config.action_low = -0.5
    assert float(policy.tokenizer.low) == -0.5
    demos = [reach_demo(np.random.default_rng(2))]
    policy.config.action_normalization = "min_max"
    with pytest.raises(ConfigError, match="norm_stats has not been fitted"):
        policy.tokenizer
    policy.fit_normalization(demos)
    policy.config.norm_stats["action"]["low"][0] -= 0.25
    assert float(policy.tokenizer.low[0]) == pytest.approx(policy.config.norm_stats["action"]["low"][0])


def test_a_checkpoint_with_hostile_stats_is_refused_in_one_line(tmp_path):
    from agentic_vla.policy import load_policy

    policy = TinyVLAPolicy(TinyVLAConfig(action_normalization="min_max"))
    policy.fit_normalization([reach_demo(np.random.default_rng(3))])
    policy.save(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["norm_stats"]["action"]["high"] = config["norm_stats"]["action"]["low"]
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ConfigError, match="high > low") as caught:
        load_policy(tmp_path)
    assert "\n" not in str(caught.value)
