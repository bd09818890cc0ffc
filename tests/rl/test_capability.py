"""Capabilities c_k and the ARS weights w_k = 1 - c_k (agentic_vla.rl.capability) on hand-computed numbers."""

import json

import numpy as np
import pytest

from agentic_vla.errors import ConfigError
from agentic_vla.rl.capability import CapabilityTracker, ars_weights, capability_ema
from agentic_vla.subgoals import SubGoal

SUBGOALS = (SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"))


def test_ars_weights_are_one_minus_the_capabilities():
    np.testing.assert_allclose(ars_weights(np.array([0.2, 0.75, 0.0])), [0.8, 0.25, 1.0])


def test_capability_ema_on_one_step():
    # c <- 0.9 * c + 0.1 * s: 0.9 * 0.5 + 0.1 * 1.0 = 0.55, 0.9 * 0.0 + 0.1 * 0.5 = 0.05.
    np.testing.assert_allclose(capability_ema(np.array([0.5, 0.0]), np.array([1.0, 0.5]), 0.9), [0.55, 0.05])
    # alpha = 0.5 weighs the old estimate and the new rate alike.
    np.testing.assert_allclose(capability_ema(np.array([0.2]), np.array([0.6]), 0.5), [0.4])


def test_capability_ema_and_weights_over_a_sequence_of_successes():
    tracker = CapabilityTracker(SUBGOALS, alpha=0.9)
    np.testing.assert_allclose(tracker.weights, [1.0, 1.0])
    # Iteration 1: 4 trajectories; sub-goal 0 achieved by all, sub-goal 1 by one.
    tracker.update(np.array([[1, 1], [1, 0], [1, 0], [1, 0]], dtype=bool))
    np.testing.assert_allclose(tracker.capabilities, [0.1, 0.025])
    np.testing.assert_allclose(tracker.weights, [0.9, 0.975])
    tracker.update(np.array([1.0, 0.5]))  # rates directly: 0.9 * 0.1 + 0.1, 0.9 * 0.025 + 0.05
    np.testing.assert_allclose(tracker.capabilities, [0.19, 0.0725])
    tracker.update(np.array([0.0, 0.0]))
    np.testing.assert_allclose(tracker.capabilities, [0.171, 0.06525])
    np.testing.assert_allclose(tracker.weights, [0.829, 0.93475])
    assert [h["iteration"] for h in tracker.history] == [1, 2, 3]
    assert tracker.history[0]["success_rate"] == [1.0, 0.25]

    restored = CapabilityTracker.from_state_dict(json.loads(json.dumps(tracker.state_dict())))
    np.testing.assert_allclose(restored.capabilities, tracker.capabilities)
    assert restored.subgoals == SUBGOALS and restored.history == tracker.history
    with pytest.raises(ValueError, match="sub-goals"):
        tracker.update(np.array([1.0, 0.0, 1.0]))



def test_a_tracker_needs_subgoals_and_a_valid_alpha():
    with pytest.raises(ValueError, match="at least one sub-goal"):
        CapabilityTracker([])
    with pytest.raises(ConfigError, match="alpha"):
        CapabilityTracker(SUBGOALS, alpha=1.0)
