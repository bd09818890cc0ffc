import numpy as np
import torch

from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.policy.training import TrainConfig, augment, bc_loss, build_chunk_dataset, train_supervised

from policy_helpers import reach_demo


def test_chunk_targets_follow_the_demo_and_mask_its_tail():
    demo = reach_demo(np.random.default_rng(0), T=10)
    policy = TinyVLAPolicy(TinyVLAConfig(chunk_size=4, n_action_steps=4))
    data = build_chunk_dataset([demo, demo], 4, policy.tokenizer)
    assert len(data) == 20 and data.targets.shape == (20, 4, 7)
    tokens = policy.tokenizer.encode(demo.actions)
    assert torch.equal(data.targets[3], tokens[3:7])
    assert data.valid[9].tolist() == [True, False, False, False]
    assert data.valid[7].tolist() == [True, True, True, False]
    assert data.inputs.instructions[0] == demo.instruction


def test_augmentation_keeps_relative_positions_consistent():
    demo = reach_demo(np.random.default_rng(0), T=5)
    policy = TinyVLAPolicy(TinyVLAConfig())
    batch = build_chunk_dataset([demo], 8, policy.tokenizer).inputs
    noisy = augment(batch, 0.01, torch.Generator().manual_seed(0))
    rel = noisy.object_poses[..., 0:3] - noisy.proprio[:, None, 0:3]
    assert torch.allclose(rel, noisy.object_poses[..., 7:10], atol=1e-5)
    assert not torch.allclose(noisy.proprio, batch.proprio)


def test_scene_shift_moves_the_whole_scene_by_one_horizontal_offset():
    demo = reach_demo(np.random.default_rng(0), T=5)
    policy = TinyVLAPolicy(TinyVLAConfig())
    batch = build_chunk_dataset([demo], 8, policy.tokenizer).inputs
    shifted = augment(batch, 0.0, torch.Generator().manual_seed(0), scene_shift=0.05)
    moved = shifted.proprio[:, 0:3] - batch.proprio[:, 0:3]
    assert torch.equal(shifted.object_poses[..., 7:10], batch.object_poses[..., 7:10])  # relative: untouched
    assert torch.allclose(shifted.object_poses[..., 0:3] - batch.object_poses[..., 0:3], moved[:, None], atol=1e-6)
    assert torch.all(moved[:, 2] == 0) and torch.all(moved[:, 0:2].abs() <= 0.05)
    assert moved[:, 0:2].abs().max() > 0.01 and len(set(moved[:, 0].tolist())) == len(moved)  # one draw per sample


def test_sft_loss_falls():
    rng = np.random.default_rng(0)
    demos = [reach_demo(rng) for _ in range(6)]
    config = TrainConfig(steps=120, batch_size=32, warmup_steps=10, log_every=20, seed=0)

    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig())
    data = build_chunk_dataset(demos, policy.config.chunk_size, policy.tokenizer)
    with torch.no_grad():
        initial, _ = bc_loss(policy.eval(), data.inputs, data.targets, data.valid)
    history = train_supervised(policy, demos, config, progress=False)
    assert [r["step"] for r in history] == [20, 40, 60, 80, 100, 120]
    assert not policy.training
    with torch.no_grad():
        final, metrics = bc_loss(policy, data.inputs, data.targets, data.valid)
    assert final < 0.5 * initial and history[-1]["loss"] < history[0]["loss"]
    assert metrics["token_accuracy"] > 0.4  # chance is 1/256


def test_sft_is_deterministic_given_the_seed():
    demos = [reach_demo(np.random.default_rng(1)) for _ in range(2)]
    runs = []
    for seed in (0, 0, 1):
        torch.manual_seed(0)  # same initial weights; the TrainConfig seed drives batches, noise, dropout
        policy = TinyVLAPolicy(TinyVLAConfig())
        history = train_supervised(policy, demos, TrainConfig(steps=10, batch_size=16, log_every=5, seed=seed),
                                   progress=False)
        runs.append(([(r["loss"], r["token_accuracy"]) for r in history], policy.state_dict()))
    assert runs[0][0] == runs[1][0] != runs[2][0]
    assert all(torch.equal(v, runs[1][1][k]) for k, v in runs[0][1].items())


def test_config_errors_say_what_to_change_and_a_fully_masked_batch_has_zero_loss():
    import pytest

    from agentic_vla.errors import ConfigError

    with pytest.raises(ConfigError, match="suggestion_fraction is a share"):
        TrainConfig(suggestion_fraction=1.5)
    with pytest.raises(ConfigError, match="steps=0"):
        TrainConfig(steps=0)
    demo = reach_demo(np.random.default_rng(0), T=6)
    policy = TinyVLAPolicy(TinyVLAConfig(chunk_size=4, n_action_steps=4))
    data = build_chunk_dataset([demo], 4, policy.tokenizer)
    loss, metrics = bc_loss(policy, data.inputs, data.targets, torch.zeros_like(data.valid))
    assert loss.item() == 0.0 and metrics["token_accuracy"] == 0.0  # not NaN


def test_gaussian_bin_targets_are_distributions_peaked_on_the_target_and_cut_at_the_edges():
    from agentic_vla.policy.training import gaussian_bin_targets

    targets = torch.tensor([0, 100, 255])
    soft = gaussian_bin_targets(targets, 256, 2.0)
    assert soft.shape == (3, 256) and torch.allclose(soft.sum(-1), torch.ones(3))
    assert soft.argmax(-1).tolist() == [0, 100, 255]
    assert torch.allclose(soft[1, 98], soft[1, 102]) and soft[1, 102] < soft[1, 101] < soft[1, 100]
    # cut to the valid bins: the edge target keeps the mass that would have fallen outside
    assert soft[0, 0] > soft[1, 100]


def test_gaussian_bin_targets_match_the_gaussian_formula_for_every_shape():
    from agentic_vla.policy.training import gaussian_bin_targets

    targets = torch.randint(0, 32, (4, 3, 7), generator=torch.Generator().manual_seed(0))
    soft = gaussian_bin_targets(targets, 32, 1.5)
    bins = torch.arange(32, dtype=torch.float32)
    direct = torch.softmax(-0.5 * ((bins - targets.unsqueeze(-1).float()) / 1.5) ** 2, dim=-1)
    assert soft.shape == (4, 3, 7, 32) and torch.allclose(soft, direct, atol=1e-7)


def test_gaussian_targets_reward_a_near_miss_that_one_hot_targets_score_like_a_far_one():
    from agentic_vla.policy.training import bc_loss

    class Fixed(torch.nn.Module):
        def __init__(self, bin_):
            super().__init__()
            self.logits = torch.full((1, 1, 1, 256), -20.0)
            self.logits[..., bin_] = 20.0

        def forward(self, batch):
            return self.logits

    target, valid = torch.tensor([[[100]]]), torch.ones(1, 1, dtype=torch.bool)
    hard = [bc_loss(Fixed(b), None, target, valid)[0].item() for b in (102, 180)]
    soft = [bc_loss(Fixed(b), None, target, valid, target_sigma_bins=4.0)[0].item() for b in (102, 180)]
    assert abs(hard[0] - hard[1]) < 1e-3  # one-hot: a miss by 2 bins costs what a miss by 80 does
    assert soft[0] < soft[1] - 2.0
    with __import__("pytest").raises(Exception, match="target_sigma_bins"):
        TrainConfig(target_sigma_bins=-1.0)


def test_ema_update_is_the_warmed_up_moving_average_and_copies_integer_buffers():
    from agentic_vla.policy.training import ema_update

    average = {"w": torch.zeros(3), "n": torch.tensor(0)}
    ema_update(average, {"w": torch.ones(3), "n": torch.tensor(7)}, step=0, decay=0.999)
    assert torch.allclose(average["w"], torch.full((3,), 0.9))  # d = min(0.999, 1/10) at step 0
    assert average["n"].item() == 7
    ema_update(average, {"w": torch.full((3,), 2.0), "n": torch.tensor(8)}, step=10_000, decay=0.5)
    assert torch.allclose(average["w"], torch.full((3,), 1.45))  # 0.5 * 0.9 + 0.5 * 2


def test_sft_with_ema_ends_on_the_averaged_weights_and_logs_the_online_ones():
    import pytest

    from agentic_vla.errors import ConfigError

    demos = [reach_demo(np.random.default_rng(2)) for _ in range(2)]
    runs = {}
    for decay in (None, 0.9):
        torch.manual_seed(0)
        policy = TinyVLAPolicy(TinyVLAConfig())
        history = train_supervised(policy, demos, TrainConfig(steps=20, batch_size=16, log_every=10, ema_decay=decay),
                                   progress=False)
        runs[decay] = ([r["loss"] for r in history], policy.state_dict())
    assert runs[None][0] == runs[0.9][0]  # the same online training
    differs = [k for k, v in runs[None][1].items() if v.is_floating_point() and not torch.equal(v, runs[0.9][1][k])]
    assert "head.weight" in differs
    with pytest.raises(ConfigError, match="ema_decay is a decay in"):
        TrainConfig(ema_decay=1.0)
