"""The scene critic (privileged state, stand-in for a VLM) on robosuite Lift: one correction, in
the documented direction convention (left = +y, forward = +x, up = +z; gripper +1 closes)."""

import numpy as np
import pytest
from tests.critics.scenes import (  # noqa: F401 (lift: a fixture)
    CLOSE, GRASP, LIFT, OPEN, PICK, REACH, context, drive, hold, lift,
)

from agentic_vla.critics.exploration import ExplorationCritic, ExplorationConfig, SceneCritic, make_explorer
from agentic_vla.subgoals import SubGoal


@pytest.fixture
def critic():
    # The phrases here all share words with the scene's names: no sentence encoder needed.
    return make_explorer(ExplorationConfig("scene", options={"use_text_encoder": False}))


def _suggest(critic, env, obs, subgoals=PICK, index=None):
    critic.begin_episode(context(env, obs), subgoals)
    return critic.suggest(context(env, obs), subgoals, index)


def test_the_scene_critic_is_labelled_a_stand_in_and_fits_the_protocol(critic):
    assert isinstance(critic, SceneCritic) and isinstance(critic, ExplorationCritic)
    assert "stand-in for a VLM" in critic.name


@pytest.mark.parametrize("side, word, sign", [(+0.08, "right", -1), (-0.08, "left", +1)])
def test_gripper_beside_the_cube_is_told_to_move_toward_it(lift, critic, side, word, sign):
    """+y is the robot's left: a gripper on the cube's left (+y) must move right (-y), and back."""
    lift.reset(seed=0)
    obs = drive(lift, [0.0, side, 0.10])
    suggestion = _suggest(critic, lift, obs)
    assert suggestion.text == f"move the gripper {word} toward the cube"
    assert suggestion.subgoal_index == 0 and suggestion.source == "scene"
    toward = lift.privileged.object_pos("cube") - lift.privileged.eef_pos()
    assert np.sign(suggestion.direction[1]) == sign and suggestion.direction[:3] @ toward > 0
    assert np.linalg.norm(suggestion.direction) == pytest.approx(1.0)


def test_gripper_behind_the_cube_is_told_to_move_forward(lift, critic):
    lift.reset(seed=0)
    obs = drive(lift, [-0.08, 0.0, 0.10])
    suggestion = _suggest(critic, lift, obs)
    assert suggestion.text == "move the gripper forward toward the cube" and suggestion.direction[0] > 0


def test_above_the_cube_with_open_fingers_lower_then_close(lift, critic):
    lift.reset(seed=0)
    obs = drive(lift, [0.0, 0.0, 0.08], OPEN)
    lower = _suggest(critic, lift, obs)
    assert lower.text == "lower the gripper toward the cube"
    assert lower.direction[2] == pytest.approx(-1.0)
    obs = drive(lift, [0.0, 0.0, 0.0], OPEN)
    close = critic.suggest(context(lift, obs), PICK, None)
    assert close.text == "close the gripper on the cube" and close.direction[6] == pytest.approx(CLOSE)
    assert close.subgoal_index == 1  # reached: the critic has moved on to the grasp


def test_closed_fingers_above_the_cube_are_told_to_open_before_lowering(lift, critic):
    lift.reset(seed=0)
    obs = drive(lift, [0.0, 0.0, 0.08], CLOSE)
    suggestion = _suggest(critic, lift, obs, [GRASP])
    assert suggestion.text == "open the gripper before lowering it" and suggestion.direction[6] == pytest.approx(OPEN)


def test_a_held_cube_is_lifted_and_a_finished_task_gets_no_suggestion(lift, critic):
    lift.reset(seed=0)
    drive(lift, [0.0, 0.0, 0.08], OPEN)
    drive(lift, [0.0, 0.0, 0.0], OPEN)
    obs = hold(lift, CLOSE, 12)
    assert lift.privileged.is_grasped("cube")
    up = _suggest(critic, lift, obs)
    assert up.text == "lift the cube up" and up.subgoal_index == 2 and up.direction[2] == pytest.approx(1.0)
    assert critic.suggest(context(lift, obs), PICK, len(PICK)) is None  # the progress critic says: all done


def test_given_index_wins_and_ungrounded_subgoals_get_nothing(lift, critic):
    obs, _ = lift.reset(seed=0)
    # The progress critic says the reach is done: the critic advises on the grasp (approach first).
    assert _suggest(critic, lift, obs, index=1).subgoal_index == 1
    assert _suggest(critic, lift, obs, [SubGoal("grasp the banana", "grasp", "banana")]) is None
    assert critic.suggest(context(lift, obs), [], None) is None
    assert _suggest(critic, lift, obs, [REACH, LIFT]).text.startswith("move the gripper")


def test_a_gripper_nearer_a_later_subgoals_object_is_told_the_order(critic):
    """libero_goal/3, "open the top drawer and put the bowl inside": the gripper starts nearer the
    bowl than the drawer, so the first correction is the order, pointing at the drawer."""
    from agentic_vla.decomposers.rule_based import parse_instruction
    from agentic_vla.envs import make_env

    env = make_env("libero_goal/3")
    try:
        obs, _ = env.reset(init_state_index=0)
        subgoals = parse_instruction(env.task.instruction)
        suggestion = _suggest(critic, env, obs, subgoals)
        assert suggestion.text == "open the top drawer before grasping the bowl" and suggestion.subgoal_index == 0
        to_drawer = env.privileged.site_pos("wooden_cabinet_1_top_region") - env.privileged.eef_pos()
        assert suggestion.direction[:3] @ to_drawer > 0
    finally:
        env.close()
