"""Scripted experts for robosuite's tasks, libero_object and libero_spatial succeed in the real simulator.

One representative task per expert family, one or two initial states each (the benchmark in
ops/bench/expert_success.py measures every task over more); plus the demo contract: recorded
actions replayed from the same initial state succeed again.
"""

import numpy as np
import pytest

from agentic_vla.data import Demo
from agentic_vla.envs import make_env
from agentic_vla.experts import expert_for, has_expert, run_expert_episode

pytestmark = pytest.mark.slow

CASES = [
    ("robosuite/lift", [0]),
    ("robosuite/stack", [1]),
    ("robosuite/pick_place_can", [2]),
    ("robosuite/nut_assembly_square", [3]),
    ("robosuite/door", [4]),
    ("libero_object/0", [0, 7]),
    ("libero_spatial/0", [0]),
    ("libero_spatial/4", [5]),  # the bowl inside an open drawer: the rim grasp must avoid the cabinet
]


@pytest.mark.parametrize("task,init_states", CASES, ids=[c[0] for c in CASES])
def test_expert_succeeds(task, init_states):
    env = make_env(task)
    try:
        for index in init_states:
            episode = run_expert_episode(env, expert_for(task), init_state_index=index, record=False)
            assert episode.success, f"{task} init state {index}: expert failed after {episode.steps} steps"
            assert env.check_success()  # the environment's own predicate, not the expert's opinion
            assert episode.steps < env.max_steps
    finally:
        env.close()


def test_recorded_demo_replays_to_success():
    task, index = "robosuite/pick_place_can", 0
    env = make_env(task)
    try:
        episode = run_expert_episode(env, expert_for(task), init_state_index=index)
        assert episode.success
        demo = episode.to_demo()
        assert isinstance(demo, Demo) and len(demo) == episode.steps
        assert demo.obs["proprio"].shape == (episode.steps, 9)
        assert demo.states.shape[0] == episode.steps
        assert np.all(np.abs(demo.actions) <= 1.0)
        assert demo.dones[-1] == 1 and demo.rewards[-1] == 1.0 and demo.rewards[:-1].sum() == 0

        obs, _ = env.reset(init_state_index=index)
        np.testing.assert_allclose(env.get_state(), demo.states[0], atol=1e-8)
        terminated = False
        for t, action in enumerate(demo.actions):
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated:
                break
        assert terminated and t == len(demo) - 1, "replayed actions must succeed on the same step"
    finally:
        env.close()


def test_dispatch_by_suite():
    assert has_expert("robosuite/door") and has_expert("libero_spatial/9") and has_expert("libero_object/9")
    # libero_goal and libero_10 are delegated to another module; asking must never fail.
    for task in ("libero_goal/0", "libero_10/0"):
        assert expert_for(task) is None or hasattr(expert_for(task), "act")
