"""Observation history: which earlier observation goes with each step, in training, rollouts, the
GRPO update and DAgger, and that TinyVLA reads it as motion. Rollouts on real robosuite Lift."""

import numpy as np
import pytest
import torch

from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.errors import ConfigError
from agentic_vla.experts import expert_for
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy, collate
from agentic_vla.policy.dagger import PolicyDrivenExpert
from agentic_vla.policy.history import ObservationHistory, history_index
from agentic_vla.policy.training import augment, build_chunk_dataset
from agentic_vla.rl.update import build_update_batch
from agentic_vla.rollout import EpisodeRequest, RolloutEngine

from policy_helpers import reach_demo


@pytest.fixture(scope="module")
def history_policy():
    torch.manual_seed(0)
    return TinyVLAPolicy(TinyVLAConfig(history_steps=8)).eval()


def _obs(value: float) -> dict:
    return {"proprio": np.full(9, value, np.float32), "object_poses": np.full((1, 14), value, np.float32)}


def test_each_step_sees_the_latest_observation_k_steps_back_or_the_first():
    assert [history_index(t, 8) for t in (0, 7, 8, 20)] == [0, 0, 0, 12]
    history = ObservationHistory(8)
    seen = []
    for step in (0, 8, 16, 21, 29, 37):  # 21: a chunk cut short by an exploration query
        history.push(step, _obs(step))
        seen.append(history.earlier(step)["proprio"][0])
    assert seen == [0, 0, 8, 8, 21, 29]
    assert history.earlier(40)["proprio"][0] == 29 and history.earlier(45)["proprio"][0] == 37
    assert len(history._obs) <= 3  # the ones a later step can still be shown, not the whole episode
    with pytest.raises(ValueError, match="pushed after"):
        history.push(21, _obs(0))


def test_the_chunk_dataset_pairs_step_t_with_step_t_minus_k():
    demo = reach_demo(np.random.default_rng(0), T=20)
    policy = TinyVLAPolicy(TinyVLAConfig(history_steps=8))
    data = build_chunk_dataset([demo], 8, policy.tokenizer, history_steps=8)
    for t in (0, 5, 8, 19):
        earlier = max(t - 8, 0)
        assert torch.equal(data.inputs.history_proprio[t], torch.from_numpy(demo.obs["proprio"][earlier]))
        assert torch.equal(data.inputs.history_object_poses[t], torch.from_numpy(demo.obs["object_poses"][earlier]))
    assert build_chunk_dataset([demo], 8, policy.tokenizer).inputs.history_proprio is None


def test_augmentation_moves_the_history_with_its_sample():
    demo = reach_demo(np.random.default_rng(1), T=20)
    batch = build_chunk_dataset([demo], 8, TinyVLAPolicy(TinyVLAConfig()).tokenizer, history_steps=8).inputs
    noisy = augment(batch, 0.01, torch.Generator().manual_seed(0), scene_shift=0.05)
    # the recorded motion survives the jitter exactly, and the history is jittered too
    assert torch.allclose(noisy.proprio[:, :3] - noisy.history_proprio[:, :3],
                          batch.proprio[:, :3] - batch.history_proprio[:, :3], atol=1e-6)
    assert not torch.allclose(noisy.history_proprio, batch.history_proprio)
    rel = noisy.history_object_poses[..., 0:3] - noisy.history_proprio[:, None, 0:3]
    assert torch.allclose(rel, noisy.history_object_poses[..., 7:10], atol=1e-5)


def test_tinyvla_reads_the_history_as_motion(history_policy):
    rng = np.random.default_rng(0)
    obs = {"proprio": rng.normal(size=9).astype(np.float32), "object_poses": rng.normal(size=(2, 14)).astype(np.float32)}
    moved = {**obs, "proprio": obs["proprio"] + np.float32(0.02)}
    names, instruction = [["cube", "plate"]], ["lift the cube"]
    with torch.no_grad():
        still = history_policy(collate([obs], names, instruction, history=[obs]))
        none = history_policy(collate([obs], names, instruction))
        moving = history_policy(collate([obs], names, instruction, history=[moved]))
    assert torch.equal(still, none)  # no history reads as no motion
    assert not torch.allclose(still, moving, atol=1e-4)


def test_without_history_steps_the_policy_and_its_weights_are_unchanged():
    torch.manual_seed(0)
    plain = TinyVLAPolicy(TinyVLAConfig())
    shapes = {k: v.shape for k, v in plain.state_dict().items()}
    widened = {k: v.shape for k, v in TinyVLAPolicy(TinyVLAConfig(history_steps=8)).state_dict().items()}
    assert shapes.keys() == widened.keys() and shapes["proprio_mlp.0.weight"] != widened["proprio_mlp.0.weight"]
    obs, moved = _obs(0.1), _obs(0.3)
    with torch.no_grad():
        assert torch.equal(plain(collate([obs], [["cube"]], ["lift the cube"], history=[moved])),
                           plain(collate([obs], [["cube"]], ["lift the cube"])))


@pytest.mark.parametrize("fields, match", [({"history_steps": -1}, "history_steps"),
                                           ({"history_steps": 4}, "not a multiple"),
                                           ({"history_steps": 8, "history_scale": 0.0}, "history_scale")])
def test_the_config_refuses_a_history_a_rollout_cannot_show(fields, match):
    with pytest.raises(ConfigError, match=match):
        TinyVLAConfig(**fields)


@pytest.mark.integration
def test_rollouts_record_the_history_and_the_update_scores_the_same_input(history_policy):
    with RolloutEngine(history_policy, EnvConfig(max_steps=30), workers=0, temperature=1.0, seed=0) as engine:
        (episode,) = engine.run([EpisodeRequest("robosuite/lift", init_state_index=0, record=True)])
    decisions = episode.decisions
    assert len(decisions) == 4  # steps 0, 8, 16, 24
    assert decisions[0].history_obs is decisions[0].obs
    for previous, decision in zip(decisions, decisions[1:]):
        assert decision.history_obs is previous.obs  # 8 steps earlier: the previous decision
    batch = build_update_batch([episode], np.array([1.0]), np.array([True]))
    with torch.no_grad():
        recomputed = history_policy.log_prob(batch.inputs, batch.tokens)
    # the ratio of the first update step is 1 only if the update sees the history the rollout saw
    np.testing.assert_allclose(recomputed.numpy(), np.stack([d.log_probs for d in decisions]), atol=1e-5)


@pytest.mark.integration
def test_dagger_shows_its_policy_the_observation_8_steps_back(history_policy, monkeypatch):
    env = make_env("robosuite/lift", EnvConfig(max_steps=20))
    seen = []
    act = history_policy.act

    def spying_act(batch, **kwargs):
        seen.append((batch.proprio[0].clone(), batch.history_proprio[0].clone()))
        return act(batch, **kwargs)

    monkeypatch.setattr(history_policy, "act", spying_act)
    try:
        driver = PolicyDrivenExpert(expert_for("robosuite/lift"), history_policy, beta=0.0, seed=0)
        obs, _ = env.reset(init_state_index=2)
        driver.reset(env, obs)
        proprio = []
        for _ in range(17):
            proprio.append(torch.from_numpy(np.asarray(obs["proprio"], np.float32)))
            obs, *_ = env.step(driver.act(env, obs))
    finally:
        env.close()
    assert len(seen) == 3  # asked at steps 0, 8 and 16
    for (current, earlier), step in zip(seen, (0, 8, 16)):
        assert torch.equal(current, proprio[step]) and torch.equal(earlier, proprio[max(step - 8, 0)])


def test_history_dropout_shows_a_share_of_samples_no_motion():
    from agentic_vla.policy.training import drop_history

    demos = [reach_demo(np.random.default_rng(i), T=20) for i in range(3)]
    batch = build_chunk_dataset(demos, 8, TinyVLAPolicy(TinyVLAConfig()).tokenizer, history_steps=8).inputs
    moving = (batch.proprio != batch.history_proprio).any(-1)
    dropped = drop_history(batch, 0.5, torch.Generator().manual_seed(0))
    still = (dropped.proprio == dropped.history_proprio).all(-1)
    share = (still & moving).sum().item() / moving.sum().item()
    assert 0.3 < share < 0.7
    kept = ~still
    assert torch.equal(dropped.history_proprio[kept], batch.history_proprio[kept])
    assert torch.equal(dropped.history_object_poses[still], dropped.object_poses[still])
    assert drop_history(batch, 0.0, torch.Generator()) is batch
