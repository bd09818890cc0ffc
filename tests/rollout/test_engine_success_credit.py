"""The engine hands the environment's success to the progress monitor: the step at which robosuite
Lift reports the cube lifted is checked and credits every sub-goal, whatever the critic says."""

import numpy as np
import pytest
import torch

from agentic_vla.critics import CriticConfig
from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.experts import expert_for
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.rollout import EpisodeRequest, RolloutEngine
from agentic_vla.subgoals import SubGoal

PICK = [SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"),
        SubGoal("lift the cube", "lift", "cube")]


class SilentCritic:
    """Scores nothing as progress: only the success credit can mark a sub-goal done."""

    name = "silent"
    requires_env = False

    def begin_episode(self, context, subgoals):
        pass

    def progress(self, context, subgoals):
        return np.zeros(len(subgoals))


@pytest.fixture(scope="module")
def lifted_state():
    """The Lift expert's state with the cube held 2 cm above robosuite's success height: one more
    step of any action keeps it above (a free fall covers 1.2 cm in one 50 ms step)."""
    env = make_env("robosuite/lift")
    try:
        obs, _ = env.reset(init_state_index=0)
        expert = expert_for("robosuite/lift")
        expert.reset(env, obs)
        goal = env.raw.model.mujoco_arena.table_offset[2] + 0.04 + 0.02
        for _ in range(150):
            obs, *_ = env.step(np.clip(expert.act(env, obs), -1, 1))
            if env.privileged.object_pos("cube")[2] > goal:
                return env.get_state()
        raise AssertionError("the Lift expert never raised the cube 2 cm above the success height")
    finally:
        env.close()


def test_a_successful_step_is_checked_and_credits_every_subgoal(lifted_state):
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig()).eval()
    critic = CriticConfig(f"{__name__}:SilentCritic")
    with RolloutEngine(policy, EnvConfig(max_steps=20), workers=0, seed=0, critic=critic) as engine:
        (episode,) = engine.run([EpisodeRequest("robosuite/lift", init_state=lifted_state, subgoals=PICK)])
    trace = episode.progress
    assert episode.success and episode.length == 1
    assert trace.steps == [0, 1] and trace.success_step == 1
    np.testing.assert_array_equal(trace.array(), [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
