"""The sub-goal weighting controls (fixed schedule, learning progress) on hand-computed numbers."""

import numpy as np
import pytest

from agentic_vla.critics import ProgressTrace
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.rewards import (
    RewardConfig,
    compute_rewards,
    fixed_schedule_weights,
    learning_progress_weights,
    update_capabilities,
)
from tasks.reward import plot_capability_curves

THREE = (SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"),
         SubGoal("lift the cube", "lift", "cube"))


def test_fixed_schedule_moves_the_focus_through_the_subgoals():
    # K = 3, N = 6: the focus floor(3 i / 6) is 0, 0, 1, 1, 2, 2.
    rows = [fixed_schedule_weights(3, i, 6, floor=0.1).tolist() for i in range(6)]
    assert rows == [[1.0, 0.1, 0.1]] * 2 + [[0.1, 1.0, 0.1]] * 2 + [[0.1, 0.1, 1.0]] * 2
    # N = 4 (not a multiple of K): floor(3 i / 4) = 0, 0, 1, 2.
    assert [int(np.argmax(fixed_schedule_weights(3, i, 4))) for i in range(4)] == [0, 0, 1, 2]
    # A resumed run asked for more iterations than its schedule knew: past N the last sub-goal stays.
    assert fixed_schedule_weights(3, 9, 6, floor=0.0).tolist() == [0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="total_iterations"):
        fixed_schedule_weights(3, 0, 0)


def test_learning_progress_weights_follow_the_change_in_capability():
    tracker = CapabilityTracker(THREE, alpha=0.5)
    # No update yet: nothing moved, uniform weights.
    np.testing.assert_allclose(learning_progress_weights(tracker, window=2, epsilon=0.1), [1 / 3] * 3)
    tracker.update(np.array([1.0, 0.0, 0.0]))  # c = [0.5, 0, 0]
    tracker.update(np.array([1.0, 1.0, 0.0]))  # c = [0.75, 0.5, 0]
    # W = 2 reaches back to the initial c = 0: LP = [0.75, 0.5, 0], sum 1.25.
    # w = 0.1 / 3 + 0.9 * LP / 1.25 = [0.0333 + 0.54, 0.0333 + 0.36, 0.0333]
    np.testing.assert_allclose(learning_progress_weights(tracker, window=2, epsilon=0.1),
                               [0.1 / 3 + 0.54, 0.1 / 3 + 0.36, 0.1 / 3])
    tracker.update(np.array([1.0, 1.0, 0.0]))  # c = [0.875, 0.75, 0]
    # W = 1: LP = |c(3) - c(2)| = [0.125, 0.25, 0], sum 0.375; with eps = 0: [1/3, 2/3, 0].
    np.testing.assert_allclose(learning_progress_weights(tracker, window=1, epsilon=0.0), [1 / 3, 2 / 3, 0.0])
    # Falling capability counts as progress too (absolute LP): sub-goal 2 drops after a rise.
    tracker.update(np.array([0.875, 0.75, 1.0]))  # c = [0.875, 0.75, 0.5]
    tracker.update(np.array([0.875, 0.75, 0.0]))  # c = [0.875, 0.75, 0.25]
    np.testing.assert_allclose(learning_progress_weights(tracker, window=1, epsilon=0.0), [0.0, 0.0, 1.0])
    assert learning_progress_weights(tracker, window=1, epsilon=0.3).sum() == pytest.approx(1.0)


def _trace(values) -> ProgressTrace:
    trace = ProgressTrace(THREE, "test")
    for step, v in zip([0, 16, 20], values):
        trace.record(step, np.array(v))
    return trace


def test_compute_rewards_with_the_controls_uses_the_same_deltas():
    traces = [_trace([[0, 0, 0], [0.5, 0.2, 0.0], [0.4, 0.3, 0.1]]),  # deltas [0.5, 0.3, 0.1]
              _trace([[0, 0, 0], [1.0, 0.95, 0.0], [1.0, 0.95, 0.0]])]  # deltas [1.0, 0.95, 0.0]
    schedule = RewardConfig(kind="fixed_schedule", schedule_floor=0.1)
    # Iteration 3 of 6: the focus is floor(3 * 3 / 6) = 1 -> w = [0.1, 1.0, 0.1].
    batch = compute_rewards([False, False], traces, schedule, None, iteration=3, total_iterations=6)
    np.testing.assert_allclose(batch.rewards, [0.05 + 0.3 + 0.01, 0.1 + 0.95 + 0.0])
    np.testing.assert_allclose(batch.weights, [0.1, 1.0, 0.1])
    with pytest.raises(ValueError, match="pass iteration and total_iterations"):
        compute_rewards([False, False], traces, schedule)

    tracker = CapabilityTracker(THREE, alpha=0.5)
    lp = RewardConfig(kind="learning_progress", lp_window=1, lp_epsilon=0.0)
    first = compute_rewards([False, False], traces, lp, tracker)
    np.testing.assert_allclose(first.weights, [1 / 3] * 3)  # nothing learnt yet
    update_capabilities(tracker, first)  # achieved at the end: [F, F, F] and [T, T, F] -> c = [0.25, 0.25, 0]
    np.testing.assert_allclose(tracker.capabilities, [0.25, 0.25, 0.0])
    second = compute_rewards([False, False], traces, lp, tracker)
    np.testing.assert_allclose(second.weights, [0.5, 0.5, 0.0])
    np.testing.assert_allclose(second.rewards, [0.25 + 0.15, 0.5 + 0.475])
    # The history keeps the control's own weights for Figure 3, next to ARS's 1 - c.
    assert tracker.history[0]["reward_kind"] == "learning_progress"
    assert tracker.history[0]["reward_weight"] == pytest.approx([1 / 3] * 3)
    assert tracker.history[0]["weight"] == pytest.approx([0.75, 0.75, 1.0])
    restored = CapabilityTracker.from_state_dict(tracker.state_dict())
    np.testing.assert_allclose(learning_progress_weights(restored, 1, 0.0), learning_progress_weights(tracker, 1, 0.0))


def test_config_checks_and_the_plot(tmp_path):
    for bad in (dict(kind="curriculum"), dict(schedule_floor=1.5), dict(lp_epsilon=-0.1), dict(lp_window=0)):
        with pytest.raises(ConfigError, match="RewardConfig"):
            RewardConfig(**bad)
    assert RewardConfig(kind="fixed_schedule").needs_critic and RewardConfig(kind="learning_progress").needs_critic
    tracker = CapabilityTracker(THREE)
    for i in range(3):
        tracker.update(np.eye(3)[i], fixed_schedule_weights(3, i, 3), "fixed_schedule")
    path = plot_capability_curves(tracker, tmp_path / "curves.png")
    assert path.stat().st_size > 1000
