import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from agentic_vla.errors import ConfigError
from agentic_vla.policy import (TinyVLAConfig, TinyVLAPolicy, VLAPolicy, collate, load_policy,
                                make_policy)

from policy_helpers import NAMES, random_observation


def test_policy_satisfies_the_protocol(policy):
    assert isinstance(policy, VLAPolicy)


def test_act_shapes_and_decoded_actions(policy, batch):
    out = policy.act(batch)
    assert out.actions.shape == out.tokens.shape == out.log_probs.shape == (4, 8, 7)
    assert out.tokens.dtype == torch.long
    assert torch.equal(out.actions, policy.tokenizer.decode(out.tokens))
    assert out.actions.abs().max() < 1


@pytest.mark.parametrize("temperature", [0.5, 1.0, 1.6])
def test_log_probs_match_a_brute_force_recomputation(policy, batch, temperature):
    generator = torch.Generator().manual_seed(1)
    out = policy.act(batch, temperature=temperature, generator=generator)
    with torch.no_grad():
        logits = policy(batch).double()  # (B, H, 7, 256)
    expected = torch.empty(out.tokens.shape, dtype=torch.float64)
    for b, h, d in np.ndindex(*out.tokens.shape):
        z = logits[b, h, d] / temperature
        expected[b, h, d] = z[out.tokens[b, h, d]] - torch.log(torch.exp(z - z.max()).sum()) - z.max()
    assert torch.allclose(out.log_probs.double(), expected, atol=1e-5)
    recomputed = policy.log_prob(batch, out.tokens, temperature=temperature)
    assert torch.allclose(recomputed, out.log_probs, atol=1e-6)


def test_log_prob_is_differentiable(batch):
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig()).eval()
    tokens = policy.act(batch).tokens
    policy.log_prob(batch, tokens).sum().backward()
    grads = [p.grad for p in policy.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


def test_greedy_is_argmax_and_low_temperature_sampling_agrees(policy, batch):
    greedy = policy.act(batch, greedy=True)
    with torch.no_grad():
        logits = policy(batch)
    assert torch.equal(greedy.tokens, logits.argmax(-1))
    temperature = 1e-4
    cold = policy.act(batch, temperature=temperature, generator=torch.Generator().manual_seed(0))
    # Where the runner-up trails by 50 T it has probability below e^-50: sampling must pick the argmax.
    # (An untrained model has near-ties elsewhere, where either token is a fair sample.)
    top2 = logits.topk(2, dim=-1).values
    clear = (top2[..., 0] - top2[..., 1]) > 50 * temperature
    assert clear.float().mean() > 0.5
    assert torch.equal(cold.tokens[clear], greedy.tokens[clear])
    with pytest.raises(ValueError, match="temperature must be positive"):
        policy.act(batch, temperature=0.0)


def test_sampling_is_reproducible_with_a_generator(policy, batch):
    a = policy.act(batch, temperature=1.6, generator=torch.Generator().manual_seed(7))
    b = policy.act(batch, temperature=1.6, generator=torch.Generator().manual_seed(7))
    c = policy.act(batch, temperature=1.6, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a.tokens, b.tokens) and not torch.equal(a.tokens, c.tokens)


def test_one_generator_per_sample_makes_a_samples_draws_independent_of_its_batch(policy, batch):
    # The rollout engine batches whichever episodes are ready, so batch membership is timing: with
    # one generator per sample, sample 2 draws the same tokens alone as beside three others.
    generators = [torch.Generator().manual_seed(s) for s in (10, 11, 12, 13)]
    together = policy.act(batch, temperature=1.2, generator=generators)
    alone = policy.act(batch.select(torch.tensor([2])), temperature=1.2, generator=[torch.Generator().manual_seed(12)])
    assert torch.equal(together.tokens[2:3], alone.tokens)
    assert not torch.equal(together.tokens[1], together.tokens[2])
    with pytest.raises(ValueError, match="one per sample"):
        policy.act(batch, generator=[torch.Generator()])


def test_entropy_is_bounded(policy, batch):
    entropy = policy.entropy(batch)
    assert entropy.shape == (4, 8, 7)
    assert torch.all(entropy >= 0) and torch.all(entropy <= np.log(256) + 1e-4)


def test_suggestion_and_padding_behave(policy, batch):
    with torch.no_grad():
        logits = policy(batch)
        no_suggestion = policy(replace(batch, suggestions=[None] * 4))
        # Padded object slots are masked out: more padding in the batch changes nothing.
        alone = policy(batch.select([1]))
    assert torch.allclose(logits[[0, 2]], no_suggestion[[0, 2]], atol=1e-6)
    assert not torch.allclose(logits[[1, 3]], no_suggestion[[1, 3]], atol=1e-3)
    assert torch.allclose(alone[0], logits[1], atol=1e-5)


def test_save_load_is_bit_exact_and_holds_no_text_encoder(policy, batch, tmp_path):
    policy.save(tmp_path / "ckpt")
    weights = load_file(tmp_path / "ckpt" / "model.safetensors")
    n_saved = sum(t.numel() for t in weights.values())
    assert n_saved == sum(p.numel() for p in policy.parameters()) < 2_000_000  # MiniLM alone is 22M
    assert not any("bert" in k or "encoder.layer" in k or "text_encoder" in k for k in weights)
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["type"] == "tiny_vla"

    for loaded in (TinyVLAPolicy.load(tmp_path / "ckpt"), load_policy(tmp_path / "ckpt")):
        assert not loaded.training
        with torch.no_grad():
            assert torch.equal(loaded(batch), policy(batch))
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        assert torch.equal(loaded.act(batch, generator=g1).tokens, policy.act(batch, generator=g2).tokens)


def test_config_round_trip_and_clear_errors():
    config = TinyVLAConfig(chunk_size=4, n_action_steps=4, use_images=True)
    assert TinyVLAConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert isinstance(make_policy(config.to_dict()), TinyVLAPolicy)
    with pytest.raises(ConfigError, match="not divisible by n_heads"):
        TinyVLAConfig(d_model=100, n_heads=3)
    with pytest.raises(ConfigError, match="exceeds chunk_size"):
        TinyVLAConfig(chunk_size=4)
    with pytest.raises(ConfigError, match="TinyVLAConfig: unknown key"):
        TinyVLAConfig.from_dict({"chunk_sise": 4})
    with pytest.raises(ConfigError, match="registered types"):
        make_policy({"type": "openvla_oft"})


def test_relative_position_scale_scales_only_the_relative_positions():
    policy = TinyVLAPolicy(TinyVLAConfig(relative_position_scale=50.0))
    poses = torch.rand(1, 2, 14)
    zeros = torch.zeros(1, 2)
    features = policy._object_features(poses, zeros, zeros)
    assert torch.allclose(features[..., 0:3], poses[..., 0:3] * 10.0)  # absolute: position_scale
    assert torch.allclose(features[..., 9:12], poses[..., 7:10] * 50.0)  # after pos (3) and rot6 (6)
    default = TinyVLAPolicy(TinyVLAConfig())._object_features(poses, zeros, zeros)
    assert torch.allclose(default[..., 9:12], poses[..., 7:10] * 10.0)
    assert TinyVLAConfig.from_dict({"relative_position_scale": 50.0}).relative_position_scale == 50.0
    with pytest.raises(ConfigError, match="relative_position_scale must be positive"):
        TinyVLAConfig(relative_position_scale=0.0)


def test_object_world_positions_off_zeroes_only_the_table_positions():
    zeros = torch.zeros(1, 2)
    poses = torch.rand(1, 2, 14)
    features = TinyVLAPolicy(TinyVLAConfig(object_world_positions=False))._object_features(poses, zeros, zeros)
    default = TinyVLAPolicy(TinyVLAConfig())._object_features(poses, zeros, zeros)
    assert torch.all(features[..., 0:3] == 0) and torch.all(default[..., 0:3] != 0)
    assert torch.equal(features[..., 3:], default[..., 3:])  # rotations and offsets untouched
    with pytest.raises(ConfigError, match="object_world_positions must be true or false"):
        TinyVLAConfig(object_world_positions="no")


def test_too_many_objects_is_a_clear_error(batch):
    policy = TinyVLAPolicy(TinyVLAConfig(max_objects=4))
    with pytest.raises(ConfigError, match="raise max_objects"):
        policy(batch)


def test_camera_mode_uses_images_of_any_size():
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig(use_images=True)).eval()
    rng = np.random.default_rng(0)
    observations = []
    for _ in range(2):
        obs = random_observation(rng, 2)
        obs["agentview_image"] = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
        obs["robot0_eye_in_hand_image"] = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
        observations.append(obs)
    batch = collate(observations, [NAMES[:2]] * 2, ["pick up the milk"] * 2)
    with torch.no_grad():
        logits = policy(batch)
        batch.images["agentview_image"] = torch.zeros_like(batch.images["agentview_image"])
        assert not torch.allclose(policy(batch), logits)
    del batch.images["agentview_image"]
    with pytest.raises(ConfigError, match="camera mode"):
        policy(batch)


def test_sampling_follows_the_temperature_scaled_distribution(policy, batch):
    n = 4000
    repeated = batch.select([0] * n)
    tokens = policy.act(repeated, temperature=2.0, generator=torch.Generator().manual_seed(0)).tokens
    with torch.no_grad():
        probs = torch.softmax(policy(batch.select([0]))[0] / 2.0, dim=-1)  # (H, 7, 256)
    bins = torch.arange(256, dtype=torch.float64)
    expected_mean = (probs.double() * bins).sum(-1)
    expected_std = ((probs.double() * bins**2).sum(-1) - expected_mean**2).sqrt()
    # The sample mean of every token position is within 4 standard errors of its expectation.
    assert torch.all((tokens.double().mean(0) - expected_mean).abs() < 4 * expected_std / n**0.5)
