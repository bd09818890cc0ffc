"""Group-relative advantages and the filter of groups without signal, on constructed groups."""

import math

import numpy as np
import pytest

from agentic_vla.rl import group_advantages, normalise_group


def test_normalise_group_divides_by_the_floored_std():
    r = np.array([1.0, 0.0, 0.0, 1.0])  # mean 0.5
    # A = (R - mean) / (max(std, floor) + eps): std 0.5 above a 0.1 floor, a 2.0 floor wins over it.
    np.testing.assert_allclose(normalise_group(r, 0.5, eps=0.0, std_floor=0.1), [1.0, -1.0, -1.0, 1.0])
    np.testing.assert_allclose(normalise_group(r, 0.5, eps=0.0, std_floor=2.0), [0.25, -0.25, -0.25, 0.25])
    np.testing.assert_allclose(normalise_group(r, 0.5, eps=0.5), [0.5, -0.5, -0.5, 0.5])


def test_advantages_are_normalised_within_each_group_and_flat_groups_are_dropped():
    # Groups interleaved on purpose: membership, not position, defines a group.
    rewards = [1, 0, 0.2, 0, 0, 0.4, 0, 0, 0.6, 1, 0, 0.8]
    groups = ["a", "a", "c", "a", "b", "c", "b", "b", "c", "a", "b", "c"]
    out = group_advantages(rewards, groups)

    # a: [1, 0, 0, 1], mean 0.5, unbiased std sqrt(1/3): +-0.5 / 0.57735
    a = 0.5 / math.sqrt(1 / 3)
    # c: [0.2, 0.4, 0.6, 0.8], mean 0.5, unbiased std sqrt(0.2 / 3)
    s = math.sqrt(0.2 / 3)
    expected = [a, -a, -0.3 / s, -a, 0, -0.1 / s, 0, 0, 0.1 / s, a, 0, 0.3 / s]
    np.testing.assert_allclose(out.advantages, expected, rtol=1e-5)
    assert out.keep.tolist() == [g != "b" for g in groups]
    stats = {g.group: g for g in out.groups}
    assert stats["b"].reason == "no reward variance" and not stats["b"].kept
    assert stats["a"].kept and stats["a"].reward_mean == pytest.approx(0.5)
    assert out.n_kept == 2
    # Kept groups' advantages are zero-mean.
    assert out.advantages[out.keep].sum() == pytest.approx(0.0, abs=1e-5)


def test_success_rate_filter_applies_only_when_successes_are_given():
    # A group of 16 with one success: std > 0, but a success rate of 1/16 lies below 0.1.
    successes = [True] + [False] * 15
    rewards = [float(s) for s in successes]
    ids = [0] * 16
    filtered = group_advantages(rewards, ids, successes=successes)
    assert not filtered.keep.any()
    assert filtered.groups[0].reason == "success rate outside [0.1, 0.9]"
    assert filtered.groups[0].success_rate == pytest.approx(1 / 16)
    assert group_advantages(rewards, ids).keep.all()  # dense-reward path: only the std filter


def test_mixed_groups_survive_the_simplevla_bounds_and_singletons_are_dropped():
    successes = [True, False, False, False, True, True, True, True]  # group 0: 1/4, group 1: all
    out = group_advantages([float(s) for s in successes] + [0.7], [0] * 4 + [1] * 4 + [2],
                           successes=successes + [False])
    reasons = [g.reason for g in out.groups]
    assert reasons == ["kept", "no reward variance", "singleton"]


def test_mismatched_inputs_are_a_clear_error():
    with pytest.raises(ValueError, match="group ids"):
        group_advantages([1.0, 0.0], [0])
    with pytest.raises(ValueError, match="successes"):
        group_advantages([1.0, 0.0], [0, 0], successes=[True])
