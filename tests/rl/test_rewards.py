"""ARS rewards and their baselines (agentic_vla.rl.rewards) on fixed, hand-computed numbers."""

import numpy as np
import pytest

from agentic_vla.critics import ProgressTrace
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.rewards import (
    RewardConfig,
    ars_reward,
    binary_reward,
    compute_rewards,
    progress_deltas,
    progress_reward,
    subgoal_achieved,
    uniform_weights,
    update_capabilities,
    with_success_term,
)
from tasks.reward import plot_capability_curves

SUBGOALS = (SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"))


def _trace(steps, values) -> ProgressTrace:
    trace = ProgressTrace(SUBGOALS, "test")
    for step, v in zip(steps, values):
        trace.record(step, np.array(v))
    return trace


def test_rewards_on_fixed_deltas():
    deltas = np.array([0.5, 0.2, 1.0])
    weights = np.array([0.1, 0.5, 1.0])
    assert ars_reward(deltas, weights) == pytest.approx(0.05 + 0.1 + 1.0)
    assert progress_reward(deltas) == pytest.approx(1.7)
    assert ars_reward(deltas, uniform_weights(3)) == pytest.approx(1.7 / 3)
    assert binary_reward(True) == 1.0 and binary_reward(False) == 0.0
    with pytest.raises(ValueError, match="one per sub-goal"):
        ars_reward(deltas, weights[:2])


def test_the_success_term_adds_coef_times_success_to_the_dense_reward():
    # R = coef * success + R_dense: 2 * 1 + 0.3 and 2 * 0 + 0.7; coef 0 is the dense reward alone.
    np.testing.assert_allclose(with_success_term([0.3, 0.7], [True, False], 2.0), [2.3, 0.7])
    np.testing.assert_allclose(with_success_term([0.3, 0.7], [True, False], 0.0), [0.3, 0.7])


def test_delta_is_the_peak_gain_and_achievement_is_read_at_milestones():
    config = RewardConfig()
    # Sub-goal 0 peaks at 0.95 at step 32 (between milestones) and falls back; sub-goal 1 holds 0.9 at 64.
    trace = _trace([0, 16, 32, 48, 64, 70], [[0.1, 0.0], [0.5, 0.0], [0.95, 0.2], [0.6, 0.5], [0.4, 0.9], [0.3, 0.7]])
    np.testing.assert_allclose(progress_deltas(trace), [0.85, 0.9])
    assert subgoal_achieved(trace, config).tolist() == [False, True]
    # The final state always counts, and step 0 never does (a sub-goal done at reset is not an achievement).
    assert subgoal_achieved(_trace([0, 16, 20], [[1.0, 0.0], [0.0, 0.0], [0.0, 0.92]]), config).tolist() == [False, True]


def test_compute_rewards_for_every_kind_and_the_capability_update(tmp_path):
    traces = [_trace([0, 16], [[0.0, 0.0], [1.0, 1.0]]), _trace([0, 16], [[0.0, 0.0], [0.5, 0.0]])]
    successes = [True, False]
    tracker = CapabilityTracker(SUBGOALS)
    tracker.capabilities = np.array([0.8, 0.2])  # reach mastered, grasp not: w = [0.2, 0.8]

    # success_coef=0: the paper's R alone (the recipe's success term is pinned in tests/rl)
    ars = compute_rewards(successes, traces, RewardConfig("ars", success_coef=0.0), tracker)
    np.testing.assert_allclose(ars.rewards, [0.2 + 0.8, 0.2 * 0.5])
    np.testing.assert_allclose(compute_rewards(successes, traces, RewardConfig("progress", success_coef=0.0)).rewards,
                               [2.0, 0.5])
    np.testing.assert_allclose(compute_rewards(successes, traces, RewardConfig("uniform", success_coef=0.0)).rewards,
                               [1.0, 0.25])
    binary = compute_rewards(successes, None, RewardConfig("binary"))
    np.testing.assert_allclose(binary.rewards, [1.0, 0.0])
    assert binary.deltas is None
    assert ars.rows()[1] == {"subgoal": "grasp the cube", "mean_delta": 0.5, "achieved": 0.5, "weight": 0.8}

    update_capabilities(tracker, ars)  # achieved: reach [1, 0] -> 0.5, grasp [1, 0] -> 0.5
    np.testing.assert_allclose(tracker.capabilities, [0.9 * 0.8 + 0.05, 0.9 * 0.2 + 0.05])
    assert plot_capability_curves(tracker, tmp_path / "fig3.png").stat().st_size > 0
    with pytest.raises(ValueError, match="dense reward"):
        update_capabilities(tracker, binary)
    with pytest.raises(ValueError, match="one progress trace per episode"):
        compute_rewards(successes, traces[:1], RewardConfig("ars"), tracker)


@pytest.mark.parametrize("kwargs, match", [
    ({"kind": "sparse"}, "kind"), ({"alpha": 1.0}, "alpha"), ({"success_threshold": 0.0}, "success_threshold"),
    ({"check_interval": 0}, "check_interval"), ({"milestone_interval": 40}, "multiple"),
])
def test_reward_config_validates_itself(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        RewardConfig(**kwargs)


def test_reward_config_defaults_follow_the_paper():
    c = RewardConfig()
    assert (c.kind, c.alpha, c.check_interval, c.milestone_interval) == ("ars", 0.9, 16, 64)
