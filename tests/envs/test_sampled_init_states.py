"""LIBERO scenes drawn by LIBERO's own placement sampler (``init_state_index >= SAMPLED_STATE_OFFSET``):
what training starts from, so that all 50 fixed states stay for evaluation."""

import numpy as np
import pytest

from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET

TASK = "libero_object/0"
SEED = SAMPLED_STATE_OFFSET + 17


@pytest.mark.parametrize("control", ["native", "robosuite"])
def test_a_sampled_placement_is_a_function_of_its_seed(control):
    env = make_env(TASK, EnvConfig(control=control, max_steps=5))
    rebuilt = make_env(TASK, EnvConfig(control=control, max_steps=5, fast_reset=False))
    try:
        first, info = env.reset(init_state_index=SEED)
        assert info["sampled"] and info["init_state_index"] == SEED
        state = env.get_state()
        for _ in range(3):
            env.step(np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.0, 1.0]))
        env.reset(init_state_index=4)  # a fixed state in between: nothing of it may leak through
        again, _ = env.reset(init_state_index=SEED)
        np.testing.assert_array_equal(env.get_state(), state)
        for key in first:
            np.testing.assert_array_equal(again[key], first[key])
        # An in-place (fast) reset draws the same scene as a rebuilt one.
        rebuilt.reset(init_state_index=SEED)
        np.testing.assert_array_equal(rebuilt.get_state(), state)

        other, _ = env.reset(init_state_index=SEED + 1)
        assert np.abs(other["object_poses"][:, :3] - first["object_poses"][:, :3]).max() > 1e-3
        # LIBERO's fixed states carry robosuite's joint noise; the sampled ones must too.
        assert np.abs(other["proprio"][:3] - first["proprio"][:3]).max() > 1e-4
        obs, _, _, _, _ = env.step(np.zeros(7))
        assert np.isfinite(obs["object_poses"]).all()
    finally:
        env.close()
        rebuilt.close()


def test_sampled_placements_are_none_of_the_fixed_states_and_look_like_them():
    env = make_env(TASK, EnvConfig(max_steps=5))
    try:
        fixed = []
        for i in range(50):
            obs, info = env.reset(init_state_index=i)
            assert not info["sampled"]
            fixed.append((env.get_state(), obs["object_poses"][:, :3]))
        sampled = []
        for seed in range(SAMPLED_STATE_OFFSET, SAMPLED_STATE_OFFSET + 8):
            obs, _ = env.reset(init_state_index=seed)
            state = env.get_state()
            # Not one of the 50 (both after the same settling steps).
            assert min(np.abs(state - f).max() for f, _ in fixed) > 1e-3
            sampled.append(obs["object_poses"][:, :3])
        # Same distribution: every object within the span the fixed states cover, give or take.
        positions = np.array([p for _, p in fixed])
        low, high = positions.min(axis=0) - 0.02, positions.max(axis=0) + 0.02
        assert ((np.array(sampled) >= low) & (np.array(sampled) <= high)).all()
    finally:
        env.close()


def test_indices_between_the_fixed_states_and_the_sampled_range_are_refused():
    env = make_env(TASK, EnvConfig(max_steps=5))
    try:
        for index in (50, SAMPLED_STATE_OFFSET - 1, -1):
            with pytest.raises(IndexError, match=r"\[0, 49\].*sampled placement"):
                env.reset(init_state_index=index)
    finally:
        env.close()


def test_a_placement_that_throws_an_object_off_the_table_is_drawn_again():
    """On libero_spatial/0 the first draw of this seed drops a bowl onto its neighbour, which throws
    it off the table (1.2 m away); the scene is drawn again from the same RNG stream."""
    env = make_env("libero_spatial/0", EnvConfig(max_steps=5))
    try:
        fixed = []
        for i in range(0, 50, 5):
            env.reset(init_state_index=i)
            fixed.append(env._movable_positions())
        centre = np.mean(fixed, axis=0)
        env.reset(init_state_index=SAMPLED_STATE_OFFSET + 8)
        state = env.get_state()
        assert np.linalg.norm((env._movable_positions() - centre)[:, :2], axis=1).max() < 0.2
        env.reset(init_state_index=SAMPLED_STATE_OFFSET + 8)
        np.testing.assert_array_equal(env.get_state(), state)
    finally:
        env.close()
