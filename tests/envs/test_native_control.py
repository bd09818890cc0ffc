"""The native control step against robosuite's own, on real robosuite and LIBERO scenes."""

import os
import subprocess
import sys

import numpy as np
import pytest

from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.envs import native
from agentic_vla.errors import ConfigError
from agentic_vla.experts.base import expert_for, run_expert_episode

REFERENCE = EnvConfig(control="robosuite", fast_reset=False, max_steps=10**6)
NATIVE = EnvConfig(control="native", fast_reset=True, max_steps=10**6)


def _positions(env) -> np.ndarray:
    """The gripper site and every body's world position: what "the same trajectory" means here."""
    data = env.raw.sim.data
    return np.concatenate([data.site_xpos[env.raw.robots[0].eef_site_id], np.asarray(data.xpos[1:]).ravel()])


def _replay(env, init_state_index: int, actions: np.ndarray) -> tuple[np.ndarray, list[dict]]:
    env.reset(init_state_index=init_state_index)
    positions, observations = [], []
    for action in actions:
        obs, *_ = env.step(action)
        positions.append(_positions(env))
        observations.append(obs)
    return np.stack(positions), observations


def _expert_actions(env, index: int, length: int, with_length: bool = False):
    """The scripted expert's actions, then a slow sweep with the gripper held as the expert left
    it, to at least ``length`` steps (contacts, grasps and free motion)."""
    episode = run_expert_episode(env, expert_for(env.task.name), init_state_index=index)
    actions = np.stack(episode.actions).astype(np.float64)
    t = np.arange(max(0, length - len(actions)), dtype=np.float64)
    sweep = np.stack([0.3 * np.sin(t / 9), 0.3 * np.cos(t / 13), 0.2 * np.sin(t / 7), 0 * t, 0 * t,
                      0.1 * np.sin(t / 11), np.full_like(t, actions[-1, 6])], axis=1)
    full = np.concatenate([actions, sweep])
    return (full, len(actions)) if with_length else full


def test_env_config_validates_control():
    with pytest.raises(ConfigError, match="control"):
        EnvConfig(control="fast")
    assert EnvConfig().control == "native" and EnvConfig().fast_reset


def test_native_torques_equal_robosuites_controller():
    """At the same state and goal, the compiled controller writes robosuite's clipped torques and
    the gripper's ramped command."""
    env = make_env("robosuite/lift", NATIVE)
    try:
        env.reset(init_state_index=2)
        rng = np.random.default_rng(0)
        robot = env.raw.robots[0]
        for _ in range(5):
            env.step(rng.uniform(-1, 1, 7))
            controller = robot.controller
            action = rng.uniform(-1, 1, 7)
            controller.update(force=True)
            controller.set_goal(action[:6])
            low, high = robot.torque_limits
            expected = np.clip(controller.run_controller(), low, high)
            ramp = np.array([-0.3, 0.3])
            ctrl = env._native.control(controller.goal_pos, controller.goal_ori, action[6], ramp)
            np.testing.assert_allclose(ctrl[robot._ref_joint_actuator_indexes], expected, rtol=0, atol=1e-9)
            step = 0.01 * np.sign(action[6])
            np.testing.assert_allclose(ramp, [-0.3 - step, 0.3 + step], atol=1e-15)
            gripper_ids = [env.raw.sim.model.actuator_name2id(a) for a in robot.gripper.actuators]
            ranges = env.raw.sim.model.actuator_ctrlrange[gripper_ids]
            np.testing.assert_allclose(ctrl[gripper_ids], ranges.mean(axis=1) + np.ptp(ranges, axis=1) / 2 * ramp)
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["robosuite/lift", "libero_spatial/0", "libero_object/0", "libero_goal/0",
                                  "libero_10/5"])
def test_same_state_and_actions_give_the_same_trajectory(task):
    """Expert actions, then free motion, >= 200 steps: positions agree within 1e-6 m at every step
    (robosuite path with hard resets as the reference, native path with its fast resets) up to the
    chaos horizon, the first step at which the reference itself moves by more than 1e-6 m when its
    actions change by 1e-7 (about one float32 ulp). Past it, a contact amplifies any rounding
    difference, the reference's own included (results/native_equivalence, --sensitivity), and
    the experts' outcomes are compared instead (the next test)."""
    env = make_env(task, NATIVE)
    try:
        actions, expert_steps = _expert_actions(env, 0, 200, with_length=True)
        native_pos, native_obs = _replay(env, 0, actions)
    finally:
        env.close()
    env = make_env(task, REFERENCE)
    try:
        ref_pos, ref_obs = _replay(env, 0, actions)
        horizon = len(actions)
        if np.abs(ref_pos - native_pos).max() >= 1e-6:  # only then is the reference's own drift needed
            self_drift = np.abs(_replay(env, 0, actions + 1e-7 * np.sign(actions))[0] - ref_pos).max(axis=1)
            horizon = int(np.argmax(self_drift > 1e-6)) if np.any(self_drift > 1e-6) else len(actions)
    finally:
        env.close()
    assert len(actions) >= 200
    assert horizon >= min(30, expert_steps), f"the reference is chaotic from step {horizon}"
    drift = np.abs(ref_pos - native_pos).max(axis=1)[:horizon]
    assert drift.max() < 1e-6, f"step {int(np.argmax(drift >= 1e-6))}: {drift.max():.2e} m"
    for a, b in list(zip(ref_obs, native_obs))[:horizon]:
        np.testing.assert_allclose(a["proprio"], b["proprio"], atol=1e-6)
        np.testing.assert_allclose(a["object_poses"], b["object_poses"], atol=1e-5)
    # The sweep moves the arm: a comparison of two standing-still trajectories would prove nothing.
    assert np.abs(np.diff(ref_pos[:horizon, :3], axis=0)).sum() > 0.2


@pytest.mark.slow
@pytest.mark.parametrize("task, indices", [("robosuite/lift", (0, 1)), ("libero_object/0", (3,))])
def test_scripted_experts_succeed_alike_on_both_paths(task, indices):
    outcomes = {}
    for name, config in (("reference", REFERENCE), ("native", NATIVE)):
        env = make_env(task, config)
        try:
            outcomes[name] = [(ep.success, ep.steps) for ep in
                              (run_expert_episode(env, expert_for(task), init_state_index=i, record=False)
                               for i in indices)]
        finally:
            env.close()
    assert outcomes["native"] == outcomes["reference"]
    assert all(success for success, _ in outcomes["native"])


def test_libero_fast_reset_reproduces_the_rebuilt_scene():
    hard = make_env("libero_10/2", EnvConfig(fast_reset=False))
    soft = make_env("libero_10/2", EnvConfig(fast_reset=True))
    try:
        action = np.array([0.2, 0.1, -0.3, 0.0, 0.0, 0.1, 1.0])
        for index in (0, 3, 7):
            hard.reset(init_state_index=index)
            soft.reset(init_state_index=index)
            np.testing.assert_array_equal(soft.get_state(), hard.get_state())
            for _ in range(15):  # the gripper ramp must restart from open, as after a rebuild
                hard.step(action)
                soft.step(action)
            np.testing.assert_array_equal(soft.get_state(), hard.get_state())
        assert soft.raw.hard_reset is False and hard.raw.hard_reset is True
    finally:
        hard.close()
        soft.close()


def test_camera_mode_renders_only_the_asked_cameras_at_the_observed_state():
    env = make_env("robosuite/lift", EnvConfig(obs_mode="camera", image_size=32, cameras=("agentview",)))
    try:
        obs, _ = env.reset(init_state_index=0)
        assert "agentview_image" in obs and "robot0_eye_in_hand_image" not in obs
        for _ in range(3):
            obs, *_ = env.step(np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
        assert obs["agentview_image"].shape == (32, 32, 3) and obs["agentview_image"].std() > 1.0
        # The same frame a render of the current state gives, upright (one rasteriser level of noise).
        again = env.render("agentview", size=32).astype(float)
        assert np.abs(again - obs["agentview_image"]).mean() < 0.1
    finally:
        env.close()


def test_unsupported_controllers_are_named():
    import robosuite

    raw = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=False,
                         use_camera_obs=False, ignore_done=True)  # robosuite 1.4's default: joint velocities
    try:
        reason = native.unsupported_reason(raw)
        assert reason is not None and "JointVelocityController" in reason
        with pytest.raises(native.NativeControlError, match="control='robosuite'"):
            native.NativeOSC(raw)
    finally:
        raw.close()


def test_without_a_compiler_the_robosuite_step_is_used_with_a_warning(tmp_path):
    """A fresh cache and no compiler: one warning line, and the environment still steps."""
    code = (
        "import logging, numpy as np\n"
        "logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(message)s')\n"
        "from agentic_vla.envs import make_env\n"
        "env = make_env('robosuite/lift')\n"
        "env.reset(init_state_index=0); env.step(np.zeros(7))\n"
        "print('control', env.control)\n"
    )
    environ = dict(os.environ, AGENTIC_VLA_CACHE=str(tmp_path), CC=str(tmp_path / "no-such-cc"))
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environ, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "control robosuite" in result.stdout
    warnings = [line for line in result.stderr.splitlines() if line.startswith("WARNING native control unavailable")]
    assert len(warnings) == 1 and "no-such-cc" in warnings[0]


def test_the_library_is_built_once_per_source_and_mujoco_version(tmp_path, monkeypatch):
    monkeypatch.setenv("AGENTIC_VLA_CACHE", str(tmp_path))
    path = native.build()
    assert path.parent == tmp_path / "native" and path.exists()
    mtime = path.stat().st_mtime_ns
    assert native.build() == path and path.stat().st_mtime_ns == mtime


def _free_joint_z(env) -> int:
    """The qpos address of the last free joint's z (an object, never the robot)."""
    model = env.raw.sim.model
    free = [j for j in range(model.njnt) if model.jnt_type[j] == 0]
    return int(model.jnt_qposadr[free[-1]]) + 2


def _reuse_scenario(env, reuse: bool) -> tuple[list, list[int]]:
    """Two episodes (the second reset rebuilds robosuite's model and soft-resets LIBERO's) with a
    mid-episode restore and an object teleported without a forward: everything a step can leave
    behind for the next, recorded bit for bit."""
    trace, reused = [], []

    def record(obs, success):
        d = env.raw.sim.data
        trace.append([env.get_state(), obs["proprio"], obs["object_poses"], np.array(success),
                      np.array(d.ncon), np.array(d.contact.geom[:d.ncon]), np.array(d.contact.dist[:d.ncon]),
                      np.array(d.xpos), np.array(d.site_xpos), np.array(d.cvel)])

    rng = np.random.default_rng(3)
    for index in (0, 1):
        env.reset(init_state_index=index)
        env._native.reuse_position = reuse
        start = env._native.reused_steps
        for k in range(100):
            obs, _, _, _, info = env.step(rng.uniform(-0.6, 0.6, 7))
            record(obs, info["success"])
            if k == 20:
                saved = env.get_state()
            elif k == 50:
                obs = env.set_state(saved)
                record(obs, env.check_success())
            elif k == 70:
                env.raw.sim.data.qpos[_free_joint_z(env)] += 0.01
        reused.append(env._native.reused_steps - start)
    return trace, reused


@pytest.mark.parametrize("task", ["libero_spatial/0", "robosuite/lift"])
def test_reusing_the_last_position_stage_changes_nothing(task):
    """The first substep of a step reuses the previous step's closing kinematics and contacts
    unless the state changed in between: trajectories, contacts, observations and success are the
    same to the bit as with the position stage recomputed every substep."""
    env = make_env(task, NATIVE)
    try:
        fast, reused = _reuse_scenario(env, True)
        slow, recomputed = _reuse_scenario(env, False)
    finally:
        env.close()
    assert len(fast) == len(slow) == 202
    for a, b in zip(fast, slow):
        for x, y in zip(a, b):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    # Every step reused it but the one after the restore and the one after the teleport.
    assert reused == [98, 98] and recomputed == [0, 0]


def test_relative_quaternions_are_the_hamilton_product_to_the_bit():
    from agentic_vla.envs.sim_env import _quat_conj_xyzw, _quat_mul_xyzw_rows, _relative_quats_xyzw

    rng = np.random.default_rng(0)
    for _ in range(200):
        q, b = rng.normal(size=4), rng.normal(size=(5, 4))
        q[rng.integers(4)] = rng.choice([0.0, -0.0, q[0]])
        assert _relative_quats_xyzw(q, b).tobytes() == _quat_mul_xyzw_rows(_quat_conj_xyzw(q), b).tobytes()


@pytest.mark.parametrize("task", ["robosuite/nut_assembly_square", "libero_spatial/0"])
def test_observations_read_what_the_object_refs_read(task):
    """``_observation`` reads through ids and array views cached per built sim: they give what
    each object's own ``pose`` reads (body, site and fixed rows alike), also after a reset that
    rebuilds the sim (robosuite tasks) or keeps it (LIBERO)."""
    from agentic_vla.envs.sim_env import _quat_conj_xyzw, _quat_mul_xyzw_rows, eef_position, finger_qpos

    env = make_env(task, NATIVE)
    try:
        rng = np.random.default_rng(1)
        sims = []
        for index in (0, 1):
            obs, _ = env.reset(init_state_index=index)
            sims.append(env.raw.sim)
            for k in range(30):
                raw = env.raw
                assert env._obs_readers.data is raw.sim.data._data
                pos = np.array([o.pose(raw)[0] for o in env.objects])
                quat = np.array([o.pose(raw)[1] for o in env.objects])
                eef = eef_position(raw)
                wxyz = raw.sim.data.body_xquat[raw.sim.model.body_name2id(raw.robots[0].robot_model.eef_name)]
                eef_quat = np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])
                expected = np.concatenate([pos, quat, pos - eef, _quat_mul_xyzw_rows(_quat_conj_xyzw(eef_quat), quat)],
                                          axis=1).astype(np.float32)
                assert obs["object_poses"].tobytes() == expected.tobytes()
                proprio = np.concatenate([eef, eef_quat, finger_qpos(raw)]).astype(np.float32)
                assert obs["proprio"].tobytes() == proprio.tobytes()
                obs, *_ = env.step(rng.uniform(-0.5, 0.5, 7))
        assert (sims[0] is sims[1]) == task.startswith("libero")
    finally:
        env.close()


def test_joint_address_lookups_are_memoized_per_built_model():
    env = make_env("libero_spatial/0", NATIVE)
    try:
        env.reset(init_state_index=0)
        model = env.raw.sim.model
        assert "get_joint_qpos_addr" in vars(model)  # installed when the native step binds
        original = type(model).get_joint_qpos_addr
        for name in model.joint_names:
            assert model.get_joint_qpos_addr(name) == original(model, name)
            assert model.get_joint_qpos_addr(name) == original(model, name)  # the memo's answer
        with pytest.raises(ValueError):
            model.get_joint_qpos_addr("no_such_joint")
    finally:
        env.close()
