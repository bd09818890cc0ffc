"""Shared scenes for the exploration tests: one robosuite Lift, and the gripper driven into place.

A plain module, not a conftest: a second `conftest` module would shadow the one that
`from conftest import` in tests/decomposers means when both folders are collected together.
"""

from __future__ import annotations

import numpy as np
import pytest

from agentic_vla.critics import CriticContext
from agentic_vla.envs import make_env
from agentic_vla.subgoals import SubGoal

REACH = SubGoal("reach the cube", "reach", "cube")
GRASP = SubGoal("grasp the cube", "grasp", "cube")
LIFT = SubGoal("lift the cube", "lift", "cube")
PICK = [REACH, GRASP, LIFT]
OPEN, CLOSE = -1.0, 1.0


@pytest.fixture(scope="module")
def lift():
    env = make_env("robosuite/lift")
    yield env
    env.close()


def drive(env, offset, grip: float = OPEN, steps: int = 40, tolerance: float = 0.003):
    """Move the gripper to ``offset`` (world frame, metres) from the cube with proportional OSC
    control, holding the gripper command; returns the last observation."""
    priv = env.privileged
    obs = None
    for _ in range(steps):
        error = priv.object_pos("cube") + np.asarray(offset) - priv.eef_pos()
        action = np.zeros(7)
        action[:3] = np.clip(12 * error, -1, 1)
        action[6] = grip
        obs, *_ = env.step(action)
        if np.linalg.norm(error) < tolerance:
            break
    return obs


def hold(env, grip: float, steps: int):
    obs = None
    for _ in range(steps):
        obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, grip], dtype=float))
    return obs


def context(env, obs, step: int = 0, **extra_obs) -> CriticContext:
    return CriticContext.from_env(env, {**obs, **extra_obs}, step)
