"""The privileged-state critic on real scenes: robosuite Lift and Door, LIBERO's libero_goal kitchen."""

import logging

import numpy as np
import pytest

from agentic_vla.critics import CriticContext, ProgressMonitor, StateProgressCritic
from agentic_vla.envs import make_env
from agentic_vla.envs.base import NOOP_ACTION
from agentic_vla.subgoals import SubGoal
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.rewards import RewardConfig, compute_rewards

REACH = SubGoal("reach the cube", "reach", "cube")
GRASP = SubGoal("grasp the cube", "grasp", "cube")
LIFT = SubGoal("lift the cube", "lift", "cube")


def _critic() -> StateProgressCritic:
    # Every phrase here shares words with a scene name: no need to load the sentence encoder.
    return StateProgressCritic(use_text_encoder=False)


def _ctx(env, obs, step=0) -> CriticContext:
    return CriticContext.from_env(env, obs, step)


@pytest.fixture(scope="module")
def lift():
    env = make_env("robosuite/lift")
    yield env
    env.close()


@pytest.fixture(scope="module")
def kitchen():
    env = make_env("libero_goal/0")  # "open the middle drawer of the cabinet"
    yield env
    env.close()


def _scripted_pick(env, obs, on_step):
    """Move above the cube, descend, close the gripper, lift: 75 steps of proportional control."""
    priv = env.privileged
    for t in range(1, 76):
        action = np.zeros(7)
        if t <= 30:
            action[:3] = np.clip(10 * (priv.object_pos("cube") - priv.eef_pos()), -1, 1)
            action[6] = -1
        elif t <= 42:
            action[6] = 1
        else:
            action[2], action[6] = 0.5, 1
        obs, *_ = env.step(action)
        on_step(t, obs)


def test_lift_reach_grasp_and_lift_rise_in_order_along_a_scripted_pick(lift):
    critic = _critic()
    subgoals = [REACH, GRASP, LIFT]
    obs, _ = lift.reset(seed=0)
    critic.begin_episode(_ctx(lift, obs), subgoals)
    np.testing.assert_array_equal(critic.progress(_ctx(lift, obs), subgoals), [0.0, 0.0, 0.0])
    history = {}
    _scripted_pick(lift, obs, lambda t, o: history.__setitem__(t, critic.progress(_ctx(lift, o, t), subgoals)))

    reach = [history[t][0] for t in range(1, 16)]
    assert all(b >= a - 1e-3 for a, b in zip(reach, reach[1:])) and 0 < reach[2] < reach[8]  # rises while moving in
    assert history[30][0] == pytest.approx(1.0) and history[30][1] == 0.0  # there, fingers still open
    assert history[44][1] == 1.0  # closed on the cube
    assert history[75][2] == pytest.approx(1.0) and lift.check_success()
    first_lift = min(t for t in history if history[t][2] > 0)
    first_grasp = min(t for t in history if history[t][1] > 0)
    assert first_lift >= first_grasp


def test_monitor_trace_of_a_scripted_pick_gives_the_ars_reward(lift):
    critic = _critic()
    monitor = ProgressMonitor(critic, [REACH, GRASP, LIFT], check_interval=16)
    obs, _ = lift.reset(seed=1)
    monitor.start(_ctx(lift, obs))
    _scripted_pick(lift, obs, lambda t, o: monitor.after_step(_ctx(lift, o, t)))
    trace = monitor.finish(_ctx(lift, lift._observation(), 75))
    assert trace.steps == [0, 16, 32, 48, 64, 75]
    rewards = compute_rewards([lift.check_success()], [trace], RewardConfig("ars", success_coef=0.0), CapabilityTracker(trace.subgoals))
    np.testing.assert_allclose(rewards.deltas[0], [1.0, 1.0, 1.0])
    assert rewards.rewards[0] == pytest.approx(3.0) and rewards.achieved[0].all()


def test_unresolvable_phrases_fall_back_to_task_success_with_a_warning(lift, caplog):
    critic = _critic()
    subgoals = [SubGoal("grasp the purple elephant", "grasp", "purple elephant"),
                SubGoal("open the cube", "open", "cube"), REACH]
    obs, _ = lift.reset(seed=2)
    with caplog.at_level(logging.WARNING, logger="agentic_vla.critics.state_progress"):
        critic.begin_episode(_ctx(lift, obs), subgoals)
        values = critic.progress(_ctx(lift, obs), subgoals)
    np.testing.assert_array_equal(values, [0.0, 0.0, 0.0])  # the task has not succeeded
    rows = critic.describe(lift, subgoals)
    assert [r["scorer"] for r in rows] == ["task_success", "task_success", "reach"]
    assert "no scene object matches 'purple elephant'" in rows[0]["note"]
    assert "no joint to open" in rows[1]["note"]
    assert sum("cannot ground" in r.message for r in caplog.records) == 2
    caplog.clear()
    critic.progress(_ctx(lift, obs), subgoals)
    assert not caplog.records  # warned once per task and sub-goal, not at every check


def test_libero_drawer_open_fraction_follows_the_slide_joint(kitchen):
    critic = _critic()
    open_middle = SubGoal("open the middle drawer of the cabinet", "open", "middle drawer of the cabinet")
    close_middle = SubGoal("close the middle drawer", "close", "middle drawer")
    open_top = SubGoal("open the top drawer", "open", "top drawer of the wooden cabinet")
    subgoals = [open_middle, close_middle, open_top]
    obs, _ = kitchen.reset(init_state_index=0)
    critic.begin_episode(_ctx(kitchen, obs), subgoals)
    # At rest at 0.0 the middle drawer is all the way in, but LIBERO's `close` holds only past 0.0:
    # full shaping (0.8), not done.
    np.testing.assert_allclose(critic.progress(_ctx(kitchen, obs), subgoals), [0.0, 0.8, 0.0], atol=0.02)
    assert not kitchen.privileged.eval_predicate(["close", "wooden_cabinet_1_middle_region"])
    rows = critic.describe(kitchen, subgoals)
    assert rows[0]["joints"] == ["wooden_cabinet_1_middle_level"] and rows[2]["joints"] == ["wooden_cabinet_1_top_level"]

    sim = kitchen.raw.sim
    sim.data.qpos[sim.model.get_joint_qpos_addr("wooden_cabinet_1_middle_level")] = -0.16  # pulled fully out
    sim.forward()
    np.testing.assert_allclose(critic.progress(_ctx(kitchen, obs), subgoals), [1.0, 0.0, 0.0], atol=1e-6)
    assert kitchen.check_success()  # the task's own predicate agrees
    sim.data.qpos[sim.model.get_joint_qpos_addr("wooden_cabinet_1_middle_level")] = -0.07  # half way
    sim.forward()
    assert critic.progress(_ctx(kitchen, obs), subgoals)[0] == pytest.approx(0.8 * 0.5)
    # 0.139 m out is past 90% of the way to LIBERO's "open" (0.14 m) but not open: not achieved.
    sim.data.qpos[sim.model.get_joint_qpos_addr("wooden_cabinet_1_middle_level")] = -0.139
    sim.forward()
    assert critic.progress(_ctx(kitchen, obs), subgoals)[0] < 0.9 and not kitchen.check_success()


def test_libero_stove_knob_and_placement_on_the_plate(kitchen):
    critic = _critic()
    stove = SubGoal("turn on the stove", "turn_on", "stove")
    place = SubGoal("put the bowl on the plate", "place", "black bowl", "plate")
    reach = SubGoal("reach the bowl", "reach", "bowl")
    subgoals = [stove, place, reach]
    obs, _ = kitchen.reset(init_state_index=0)
    critic.begin_episode(_ctx(kitchen, obs), subgoals)
    np.testing.assert_allclose(critic.progress(_ctx(kitchen, obs), subgoals), [0.0, 0.0, 0.0], atol=1e-6)

    sim = kitchen.raw.sim
    sim.data.qpos[sim.model.get_joint_qpos_addr("flat_stove_1_button")] = 0.25  # half way to "on" (0.5 rad)
    start, _ = sim.model.get_joint_qpos_addr("akita_black_bowl_1_joint0")
    sim.data.qpos[start:start + 3] = kitchen.privileged.object_pos("plate") + [0.0, 0.0, 0.01]
    sim.forward()
    for _ in range(15):  # let the bowl come to rest on the plate
        obs, *_ = kitchen.step(NOOP_ACTION)
    assert kitchen.privileged.eval_predicate(["on", "akita_black_bowl_1", "plate_1"])
    progress = critic.progress(_ctx(kitchen, obs, 15), subgoals)
    assert progress[0] == pytest.approx(0.8 * 0.5, abs=0.02)  # half the shaping, not on
    assert progress[1] == 1.0  # LIBERO's `on` predicate holds
    assert critic.describe(kitchen, subgoals)[1]["settled_by"] == "predicate"


def test_robosuite_door_opens_with_its_hinge():
    env = make_env("robosuite/door")
    try:
        critic = _critic()
        subgoals = [SubGoal("open the door", "open", "door"), SubGoal("reach the door handle", "reach", "door handle")]
        obs, _ = env.reset(seed=0)
        critic.begin_episode(_ctx(env, obs), subgoals)
        assert critic.progress(_ctx(env, obs), subgoals)[0] == pytest.approx(0.0, abs=1e-6)
        assert critic.describe(env, subgoals)[0]["joints"] == ["Door_hinge"]
        sim = env.raw.sim
        sim.data.qpos[sim.model.get_joint_qpos_addr("Door_hinge")] = 0.3  # robosuite's success: hinge > 0.3
        sim.forward()
        assert critic.progress(_ctx(env, obs), subgoals)[0] == pytest.approx(0.8) and not env.check_success()
        sim.data.qpos[sim.model.get_joint_qpos_addr("Door_hinge")] = 0.31
        sim.forward()
        assert critic.progress(_ctx(env, obs), subgoals)[0] == pytest.approx(1.0) and env.check_success()
    finally:
        env.close()
