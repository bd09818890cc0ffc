"""The direction of Adaptive Reward Synthesis under w_k = 1 - c_k: more progress earns more
reward, the same progress earns more on the sub-goal the policy has mastered less, achieving a
sub-goal lowers its weight, and the reward order carries into GRPO's advantages."""

import numpy as np

from agentic_vla.critics import ProgressTrace
from agentic_vla.rl import group_advantages
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.rewards import RewardConfig, compute_rewards, update_capabilities
from agentic_vla.subgoals import SubGoal

SUBGOALS = (SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"))
ARS = RewardConfig("ars")


def _trace(peak: list[float], start: float = 0.1) -> ProgressTrace:
    """Progress from ``start`` up to ``peak`` at step 16, then a little back at step 32."""
    trace = ProgressTrace(SUBGOALS, "test")
    trace.record(0, np.full(len(SUBGOALS), start))
    trace.record(16, np.array(peak))
    trace.record(32, np.maximum(np.array(peak) - 0.05, start))
    return trace


def _tracker_that_mastered_reach(iterations: int = 10) -> CapabilityTracker:
    """Every past iteration reached the cube, none grasped it: c ~ [0.65, 0], w ~ [0.35, 1]."""
    tracker = CapabilityTracker(SUBGOALS, alpha=0.9)
    for _ in range(iterations):
        tracker.update(np.array([1.0, 0.0]))
    return tracker


def test_achieving_a_subgoal_raises_its_capability_and_lowers_its_weight():
    tracker = CapabilityTracker(SUBGOALS, alpha=0.9)
    history = [tracker.weights.copy()]
    for _ in range(5):
        tracker.update(np.array([[True, False], [True, False], [False, False], [True, False]]))
        history.append(tracker.weights.copy())
    history = np.array(history)
    assert np.all(np.diff(history[:, 0]) < 0)  # reach, achieved 3 in 4: its weight falls every iteration
    np.testing.assert_array_equal(history[:, 1], 1.0)  # grasp, never achieved: keeps the full weight
    assert 0.0 < tracker.capabilities[0] < 0.75  # an average of past rates, approaching 0.75 from below


def test_more_progress_on_either_subgoal_earns_more_reward():
    tracker = _tracker_that_mastered_reach()
    base, more_reach, more_grasp = _trace([0.3, 0.3]), _trace([0.7, 0.3]), _trace([0.3, 0.7])
    rewards = compute_rewards([False] * 3, [base, more_reach, more_grasp], ARS, tracker).rewards
    assert rewards[1] > rewards[0] and rewards[2] > rewards[0], rewards
    assert rewards[0] > 0  # progress on sub-goals that are not mastered is worth something


def test_the_same_progress_pays_more_on_the_less_mastered_subgoal():
    gain_on_reach, gain_on_grasp = _trace([0.6, 0.1]), _trace([0.1, 0.6])
    tracker = _tracker_that_mastered_reach()
    assert tracker.weights[0] < tracker.weights[1]
    r = compute_rewards([False, False], [gain_on_reach, gain_on_grasp], ARS, tracker).rewards
    assert r[1] > r[0], r

    # Once grasping is mastered better than reaching (the capabilities of later iterations), the order turns.
    for _ in range(20):
        update_capabilities(tracker, compute_rewards([True], [_trace([0.1, 1.0])], ARS, tracker))
    assert tracker.weights[1] < tracker.weights[0]
    r = compute_rewards([False, False], [gain_on_reach, gain_on_grasp], ARS, tracker).rewards
    assert r[0] > r[1], r


def test_the_reward_order_becomes_the_advantage_order():
    tracker = _tracker_that_mastered_reach()
    traces = [_trace([0.1, 0.1]), _trace([0.5, 0.1]), _trace([0.5, 0.5]), _trace([0.9, 0.9])]
    rewards = compute_rewards([False] * 4, traces, ARS, tracker).rewards
    advantages = group_advantages(rewards, [0] * 4).advantages
    assert np.all(np.diff(rewards) > 0) and np.all(np.diff(advantages) > 0), (rewards, advantages)
    assert advantages[0] < 0 < advantages[-1]
