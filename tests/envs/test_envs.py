"""Real robosuite and LIBERO environments behind the project's interface."""

import numpy as np
import pytest

from agentic_vla.envs import EnvConfig, get_task, list_tasks, make_env, validate_instruction
from agentic_vla.errors import ConfigError, InvalidInstructionError, UnknownTaskError


def test_registry_holds_robosuite_and_all_40_libero_tasks():
    names = [s.name for s in list_tasks()]
    assert len([n for n in names if n.startswith("robosuite/")]) == 9
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
        specs = list_tasks(suite)
        assert len(specs) == 10
        assert all(s.n_init_states == 50 for s in specs)
    assert get_task("robosuite/lift").instruction == "lift the cube"
    # A LIBERO task is also reachable by its own long name.
    assert get_task("pick_up_the_alphabet_soup_and_place_it_in_the_basket").name == "libero_object/0"
    assert [get_task(f"{s}/0").max_steps for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] \
        == [220, 280, 300, 520]


def test_unknown_task_is_a_clear_error_listing_what_exists():
    with pytest.raises(UnknownTaskError) as err:
        get_task("robosuite/lfit")
    message = str(err.value)
    assert "robosuite/lift" in message and "libero_10/9" in message and "Did you mean" in message
    with pytest.raises(UnknownTaskError):
        list_tasks("libero_100")


@pytest.mark.parametrize("bad", ["", "   ", "!!!", "a" * 600, "lift\x00 the cube", None, 3])
def test_malformed_instruction_is_rejected(bad):
    with pytest.raises(InvalidInstructionError):
        validate_instruction(bad)


def test_instruction_whitespace_is_normalised():
    assert validate_instruction("  lift   the\tcube ") == "lift the cube"


def test_env_config_validates_itself():
    with pytest.raises(ConfigError, match="obs_mode"):
        EnvConfig(obs_mode="rgbd")
    with pytest.raises(ConfigError, match="cameras"):
        EnvConfig(cameras=("frontview_hd",))


def _check_obs(env, obs):
    assert obs["proprio"].shape == (9,) and obs["proprio"].dtype == np.float32
    assert obs["object_poses"].shape == (len(env.object_names), 14)
    assert env.object_names == env.task.object_names
    # The relative position is the object minus the gripper.
    np.testing.assert_allclose(obs["object_poses"][:, 7:10], obs["object_poses"][:, 0:3] - obs["proprio"][None, 0:3],
                               atol=1e-5)


@pytest.mark.parametrize("name", ["robosuite/lift", "robosuite/stack", "robosuite/pick_place_can",
                                  "robosuite/nut_assembly_round", "robosuite/door",
                                  "libero_spatial/0", "libero_object/3", "libero_goal/1", "libero_10/3"])
def test_construct_reset_and_step(name):
    env = make_env(name, EnvConfig(max_steps=5))
    try:
        obs, info = env.reset(init_state_index=1)
        _check_obs(env, obs)
        rng = np.random.default_rng(0)
        for t in range(5):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 7))
            _check_obs(env, obs)
            assert reward in (0.0, 1.0) and reward == float(terminated)
        assert truncated and not terminated and info["steps"] == 5
    finally:
        env.close()


@pytest.mark.parametrize("name", ["robosuite/pick_place_can", "libero_10/3"])
def test_same_initial_state_gives_the_same_observation(name):
    env = make_env(name)
    try:
        first, _ = env.reset(init_state_index=4)
        other, _ = env.reset(init_state_index=5)
        again, _ = env.reset(init_state_index=4)
        for key in first:
            np.testing.assert_array_equal(first[key], again[key])
        assert not np.array_equal(first["object_poses"], other["object_poses"])
        # A flattened state restores exactly, which is how a GRPO group shares a start.
        state = env.get_state()
        env.step(np.ones(7))
        restored, _ = env.reset(init_state=state)
        np.testing.assert_array_equal(env.get_state(), state)
        for key in first:
            np.testing.assert_array_equal(restored[key], first[key])
    finally:
        env.close()


def test_libero_init_state_index_out_of_range():
    env = make_env("libero_object/0")
    try:
        with pytest.raises(IndexError, match=r"\[0, 49\]"):
            env.reset(init_state_index=50)
    finally:
        env.close()


def test_success_comes_from_the_simulators_own_check():
    """Teleport the soup into the basket: LIBERO's BDDL predicate, not our code, must say success."""
    env = make_env("libero_object/0")
    try:
        env.reset(init_state_index=0)
        priv = env.privileged
        assert not env.check_success()
        assert priv.goal_predicates() == [["in", "alphabet_soup_1", "basket_1_contain_region"]]
        basket = priv.object_pos("basket")
        sim = env.raw.sim
        joint = env.raw.objects_dict["alphabet_soup_1"].joints[-1]
        qpos = np.array(sim.data.get_joint_qpos(joint))
        qpos[:3] = basket + np.array([0.0, 0.0, 0.06])
        sim.data.set_joint_qpos(joint, qpos)
        sim.forward()
        terminated = False
        for _ in range(40):
            _, _, terminated, _, _ = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
            if terminated:
                break
        assert terminated and env.check_success()
        assert priv.eval_predicate(["in", "alphabet_soup_1", "basket_1_contain_region"])
    finally:
        env.close()


def test_privileged_state_reads_joints_and_grasps():
    env = make_env("robosuite/door")
    try:
        env.reset(init_state_index=0)
        priv = env.privileged
        assert abs(priv.joint_qpos("Door_hinge")) < 1e-3  # the door starts closed
        assert not priv.is_grasped("door")
        np.testing.assert_allclose(priv.eef_pos(), env.raw.sim.data.site_xpos[env.raw.robots[0].eef_site_id])
    finally:
        env.close()


def test_camera_mode_gives_upright_images_of_the_configured_size():
    env = make_env("libero_object/0", EnvConfig(obs_mode="camera", image_size=48, max_steps=3))
    try:
        obs, _ = env.reset(init_state_index=0)
        for key in ("agentview_image", "robot0_eye_in_hand_image"):
            assert obs[key].shape == (48, 48, 3) and obs[key].dtype == np.uint8
            assert obs[key].std() > 1.0  # a rendered scene, not a blank buffer
        # Upright: robosuite's raw buffer is stored bottom row first (OpenGL); we flip it.
        raw = env.raw._get_observations(force_update=True)["agentview_image"].astype(float)
        image = obs["agentview_image"].astype(float)
        # Re-rendering may differ by one intensity level at a few pixels (software rasteriser).
        assert np.abs(image - raw[::-1]).mean() < 0.1 < np.abs(image - raw).mean()
        frame = env.render("agentview", size=32)
        assert frame.shape == (32, 32, 3)
    finally:
        env.close()


def test_hard_resets_leave_one_sim_alive_without_robosuites_full_collection():
    """robosuite frees the old sim on every hard reset and ended each with a full gc.collect();
    the environments collect the youngest generation only, so the old sims must go by reference
    count: after many resets exactly one MjSim is alive, without a full collection."""
    import gc

    import robosuite.utils.binding_utils as binding

    def sims() -> int:
        return sum(type(o).__name__ == "MjSim" for o in gc.get_objects())

    env = make_env("robosuite/lift")
    try:
        assert binding.gc.collect.__qualname__ == "_YoungGC.collect"
        env.reset(seed=0)
        # Earlier tests' closed envs wait for a full collection: do it now, and keep the automatic
        # collector off, so that only what the resets free can change the count.
        gc.collect()
        gc.disable()
        before = sims()
        for seed in range(1, 16):
            env.reset(seed=seed)
        assert sims() == before
    finally:
        gc.enable()
        env.close()
