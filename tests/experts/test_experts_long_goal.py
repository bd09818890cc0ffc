"""The goal-driven LIBERO experts solve representative libero_10 and libero_goal tasks.

One episode per task, from a fixed initial state; success is the environment's own check.
The tasks cover the skills the planner composes: two objects into one basket, twisting a stove
knob then placing a moka pot on the stove, pulling a drawer open, putting a bowl into an open
drawer and pushing it shut, and sliding a mug into a microwave and swinging its door shut.
"""

import dataclasses

import pytest

from agentic_vla.envs import get_task, make_env
from agentic_vla.experts.base import expert_for, run_expert_episode
from agentic_vla.experts.libero_long_goal import make_expert


@pytest.mark.parametrize("task, init_state", [
    ("libero_10/0", 0),   # put both the alphabet soup and the tomato sauce in the basket
    ("libero_10/2", 0),   # turn on the stove and put the moka pot on it
    ("libero_goal/0", 0),  # open the middle drawer of the cabinet
    ("libero_10/3", 0),   # put the black bowl in the bottom drawer of the cabinet and close it
    ("libero_10/9", 0),   # put the yellow and white mug in the microwave and close it
])
def test_expert_solves_task(task, init_state):
    env = make_env(task)
    try:
        expert = expert_for(task)
        assert expert is not None
        episode = run_expert_episode(env, expert, init_state_index=init_state, record=False)
        assert episode.success, f"{task} init {init_state}: last phase {expert.phase!r} after {episode.steps} steps"
        assert env.check_success()
    finally:
        env.close()


def test_no_expert_for_a_goal_without_a_skill():
    # Opening a hinged door has no skill: the planner says so instead of failing mid-episode.
    spec = get_task("libero_10/9")
    spec = dataclasses.replace(spec, metadata={**spec.metadata, "goal": [["open", "microwave_1"]]})
    assert make_expert(spec) is None
