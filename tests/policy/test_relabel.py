"""Hindsight suggestion relabelling: the text describes the demonstrated motion, in the scene
critic's own phrases, and SFT attaches it to the requested share of samples."""

import numpy as np
import pytest
import torch

from agentic_vla.critics.exploration import direction_from_text, motion_phrase
from agentic_vla.data.demo import Demo
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy, collate
from agentic_vla.policy import training
from agentic_vla.policy.relabel import (
    attach_suggestions,
    hindsight_suggestion,
    hindsight_suggestions,
    instructed_objects,
)
from agentic_vla.policy.training import TrainConfig, train_supervised
from tests.critics.scenes import CLOSE, OPEN, context, drive, lift  # noqa: F401 (lift: a fixture)


def chunk(translation, grip=OPEN, steps: int = 8) -> np.ndarray:
    actions = np.zeros((steps, 7))
    actions[:, :3] = translation
    actions[:, 6] = grip
    return actions


@pytest.mark.parametrize("translation, grip, previous, expected", [
    ([0.0, 0.5, 0.0], OPEN, OPEN, "move the gripper left toward the cube"),  # +y: the robot's left
    ([0.0, -0.5, 0.0], OPEN, OPEN, "move the gripper right toward the cube"),
    ([0.6, 0.4, 0.0], OPEN, OPEN, "move the gripper forward and left toward the cube"),
    ([0.1, 0.0, -0.7], OPEN, OPEN, "lower the gripper toward the cube"),  # across < half of down
    ([0.4, 0.0, -0.7], OPEN, OPEN, "move the gripper forward toward the cube"),  # across first
    ([0.0, 0.0, 0.6], CLOSE, CLOSE, "lift the cube up"),  # the gripper is closed: holding
    ([0.0, 0.0, 0.0], CLOSE, OPEN, "close the gripper on the cube"),  # a grip change wins
    ([0.0, 0.0, -0.2], OPEN, CLOSE, "open the gripper to release the cube"),
    ([0.01, 0.0, 0.0], OPEN, OPEN, None),  # barely moving: nothing to say
])
def test_relabelled_text_describes_the_chunk(translation, grip, previous, expected):
    assert hindsight_suggestion(chunk(translation, grip), previous, "cube") == expected


def test_holding_and_carrying_toward_the_target_names_both():
    assert hindsight_suggestion(chunk([-0.5, 0.0, 0.0], CLOSE), CLOSE, "bowl", "plate") == \
        "move the bowl back toward the plate"


def test_relabelled_direction_agrees_with_the_demonstrated_motion_on_every_named_axis():
    """Random chunks: every axis the text names moved that way, and it is one of the large ones."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        translation = rng.uniform(-1, 1, 3)
        text = hindsight_suggestion(chunk(translation), OPEN, "cube")
        hint = direction_from_text(text)
        named = np.flatnonzero(hint[:3])
        assert len(named) and np.all(np.sign(hint[named]) == np.sign(translation[named])), (translation, text)
        plane = [0, 1] if named[0] < 2 else [2]  # across or up/down, never both
        assert set(named) <= set(plane) and abs(translation[named]).min() >= 0.5 * abs(translation[plane]).max()
        assert hint[:3] @ translation > 0
        phrase, direction = motion_phrase(translation * np.isin(np.arange(3), plane), "cube")
        assert phrase == text
        np.testing.assert_allclose(direction, hint)  # text and vector say the same thing


def test_relabelling_a_real_approach_agrees_with_the_scene_critic(lift):
    """Drive the gripper to the cube in Lift and record the actions: the hindsight suggestion of the
    first chunk and the scene critic's suggestion at its start point the same way."""
    from agentic_vla.critics.exploration import ExplorationConfig, make_explorer
    from tests.critics.scenes import PICK

    obs, _ = lift.reset(seed=0)
    obs = drive(lift, [0.0, 0.10, 0.08])  # the robot's left of the cube, above it
    critic = make_explorer(ExplorationConfig("scene", options={"use_text_encoder": False}))
    critic.begin_episode(context(lift, obs), PICK)
    scene = critic.suggest(context(lift, obs), PICK, None)
    priv, actions = lift.privileged, []
    for _ in range(8):
        action = np.zeros(7)
        action[:3] = np.clip(12 * (priv.object_pos("cube") + [0, 0, 0.08] - priv.eef_pos()), -1, 1)
        action[6] = OPEN
        actions.append(action)
        lift.step(action)
    text = hindsight_suggestion(np.array(actions), OPEN, "cube")
    assert text == scene.text == "move the gripper right toward the cube"


def test_instructed_objects_follow_the_instruction_words():
    assert instructed_objects("lift the cube", ["cube"]) == ("cube", "")
    assert instructed_objects("pick up the black bowl and place it on the plate",
                              ["akita black bowl", "plate", "cookie box"]) == ("black bowl", "plate")
    assert instructed_objects("put the milk carton into its compartment of the bin",
                              ["milk carton", "milk carton compartment"]) == ("milk carton", "milk carton compartment")
    assert instructed_objects("wave", ["cube"]) == (None, "")


def _demo(T: int = 12) -> Demo:
    actions = np.zeros((T, 7))
    actions[:6, 1] = 0.5  # left, then down with the gripper open, then closing at step 10
    actions[6:9, 2] = -0.5
    actions[:, 6] = OPEN
    actions[10:, 6] = CLOSE
    obs = {"proprio": np.zeros((T, 9), np.float32), "object_poses": np.zeros((T, 1, 14), np.float32)}
    return Demo("robosuite/lift", "lift the cube", actions, obs, ["cube"])


def test_one_suggestion_per_demo_step_in_dataset_order():
    texts = hindsight_suggestions([_demo(), _demo()], horizon=4)
    assert len(texts) == 24 and texts[:12] == texts[12:]
    assert texts[0] == "move the gripper left toward the cube"
    assert texts[5] == texts[6] == "lower the gripper toward the cube"  # a[5:9] is mostly down
    assert texts[7] == texts[10] == "close the gripper on the cube"  # a[7:11] closes at step 10
    assert texts[11] is None  # closed already, not moving


def test_attach_suggestions_keeps_the_requested_share():
    batch = collate([{"proprio": np.zeros(9), "object_poses": np.zeros((1, 14))}] * 400, [["cube"]] * 400,
                    ["lift the cube"] * 400)
    texts = ["lower the gripper toward the cube"] * 400
    generator = torch.Generator().manual_seed(0)
    assert attach_suggestions(batch, texts, 0.0, generator).suggestions == [None] * 400
    assert attach_suggestions(batch, texts, 1.0, generator).suggestions == texts
    half = attach_suggestions(batch, texts, 0.5, generator).suggestions
    assert 0.4 < sum(s is not None for s in half) / 400 < 0.6


def test_sft_trains_on_relabelled_samples_only_when_asked(monkeypatch):
    seen = []
    real_loss = training.bc_loss

    def spy(policy, batch, targets, valid, **kwargs):
        seen.append(list(batch.suggestions))
        return real_loss(policy, batch, targets, valid, **kwargs)

    monkeypatch.setattr(training, "bc_loss", spy)
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig(chunk_size=4, n_action_steps=4))
    demos = [_demo()]
    train_supervised(policy, demos, TrainConfig(steps=2, batch_size=16, warmup_steps=1), progress=False)
    assert all(s is None for batch in seen for s in batch)  # the default: instructions alone, as before
    seen.clear()
    train_supervised(policy, demos, TrainConfig(steps=2, batch_size=16, warmup_steps=1, suggestion_fraction=1.0),
                     progress=False)
    attached = [s for batch in seen for s in batch if s is not None]
    assert len(attached) > 16 and set(attached) <= set(hindsight_suggestions(demos, 4))
    with pytest.raises(ValueError, match="suggestion_fraction"):
        TrainConfig(suggestion_fraction=1.5)


def test_word_tokens_are_opt_in_and_keep_default_checkpoints_loadable(tmp_path):
    """``suggestion_encoding="sentence+words"`` adds parameters only when asked: a default policy's
    state_dict is what every earlier checkpoint holds, and both kinds round-trip through save/load."""
    from agentic_vla.errors import ConfigError
    from agentic_vla.policy import load_policy
    from agentic_vla.policy.modeling_tiny_vla import suggestion_words

    torch.manual_seed(0)
    plain = TinyVLAPolicy(TinyVLAConfig(d_model=32, ff_dim=64, n_layers=1))
    worded = TinyVLAPolicy(TinyVLAConfig(d_model=32, ff_dim=64, n_layers=1, suggestion_encoding="sentence+words"))
    assert not any("suggestion_word" in k for k in plain.state_dict())
    assert set(worded.state_dict()) - set(plain.state_dict()) == {
        "suggestion_word_proj.weight", "suggestion_word_proj.bias", "suggestion_word_slot"}
    old_config = plain.config.to_dict()
    del old_config["suggestion_encoding"], old_config["max_suggestion_words"]  # a config saved before the flag
    assert TinyVLAConfig.from_dict(old_config).suggestion_encoding == "sentence"

    batch = collate([{"proprio": np.zeros(9), "object_poses": np.zeros((1, 14))}] * 3, [["cube"]] * 3,
                    ["lift the cube"] * 3, [None, "move the gripper left toward the cube", "lift the cube up"])
    for policy, name in ((plain, "plain"), (worded, "worded")):
        policy.eval()
        policy.save(tmp_path / name)
        again = load_policy(tmp_path / name)
        torch.testing.assert_close(again(batch), policy(batch))
    # The word tokens are real inputs: changing only the direction word changes the logits.
    right = collate([{"proprio": np.zeros(9), "object_poses": np.zeros((1, 14))}], [["cube"]], ["lift the cube"],
                    ["move the gripper right toward the cube"])
    left = collate([{"proprio": np.zeros(9), "object_poses": np.zeros((1, 14))}], [["cube"]], ["lift the cube"],
                   ["move the gripper left toward the cube"])
    assert not torch.allclose(worded(left), worded(right))
    assert suggestion_words("Move the gripper LEFT toward the cube.", 12) == ["move", "gripper", "left", "toward",
                                                                              "cube"]
    assert suggestion_words(None, 12) == [] and len(suggestion_words("a b c d e", 3)) == 3
    with pytest.raises(ConfigError, match="suggestion_encoding"):
        TinyVLAConfig(suggestion_encoding="bag-of-words")
