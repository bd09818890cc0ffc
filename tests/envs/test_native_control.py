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


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return np.ascontiguousarray(q if np.linalg.det(q) > 0 else -q)


def _random_goal_actions(rng, n: int) -> np.ndarray:
    """Beyond the input limits, at them, inside, tiny, and with all or some rotation zeros."""
    actions = rng.uniform(-1.6, 1.6, (n, 6)) * rng.choice([1.0, 1e-3, 1e-9], (n, 1))
    actions[0::5, 3:] = 0.0
    actions[1::5, 3 + rng.integers(3)] = 0.0
    actions[2::5] = rng.choice([-1.0, 1.0], (len(actions[2::5]), 6))
    actions[3::7, 4] = -0.0
    return actions


def _robosuite_goal(controller, action, ee_pos, ee_ori, previous_ori):
    controller.ee_pos, controller.ee_ori_mat = ee_pos.copy(), ee_ori.copy()
    controller.goal_ori = previous_ori.copy()
    controller.new_update = False
    controller.set_goal(action)
    return np.array(controller.goal_pos), np.array(controller.goal_ori)


def test_compiled_goal_equals_robosuites_set_goal():
    """For random actions (clipped at the input limits, zero rotations keeping the previous goal)
    and random poses, with robosuite's default scaling and an asymmetric one, the compiled goal
    is robosuite's set_goal output to 1e-12."""
    env = make_env("robosuite/lift", NATIVE)
    try:
        env.reset(init_state_index=1)
        nat, c = env._native, env.raw.robots[0].controller
        assert nat.goal_fallback is None
        rng = np.random.default_rng(5)
        scalings = [None, dict(input_max=np.array([1.0, 0.5, 2.0, 1.0, 0.8, 1.5]),
                               input_min=np.array([-1.0, -0.7, -1.0, -0.2, -0.8, -1.0]),
                               output_max=np.array([0.05, 0.02, 0.08, 0.5, 0.3, 0.7]),
                               output_min=np.array([-0.03, -0.05, -0.02, -0.4, -0.3, -0.2]))]
        for scaling in scalings:
            if scaling is not None:
                for name, value in scaling.items():
                    setattr(c, name, value)
                c.action_scale = None  # scale_action recomputes it on its next call, bind() does now
                nat.bind()
            for k, action in enumerate(_random_goal_actions(rng, 400)):
                ee_pos, ee_ori, previous = rng.uniform(-1, 1.5, 3), _random_rotation(rng), _random_rotation(rng)
                got_pos, got_ori = nat.goal(action, ee_pos, ee_ori, previous)
                want_pos, want_ori = _robosuite_goal(c, action, ee_pos, ee_ori, previous)
                np.testing.assert_allclose(got_pos, want_pos, rtol=0, atol=1e-12)
                np.testing.assert_allclose(got_ori, want_ori, rtol=0, atol=1e-12)
                clipped = np.clip(action, c.input_min, c.input_max)
                scaled = (clipped - c.action_input_transform) * c.action_scale + c.action_output_transform
                if not np.any(scaled[3:] != 0):
                    assert got_ori.tobytes() == previous.tobytes()
            # The clip is robosuite's: beyond the limits gives the limit's goal.
            ee_pos, ee_ori, previous = np.zeros(3), np.eye(3), np.eye(3)
            over = nat.goal(3 * c.input_max, ee_pos, ee_ori, previous)
            at = nat.goal(c.input_max, ee_pos, ee_ori, previous)
            assert all(a.tobytes() == b.tobytes() for a, b in zip(over, at))
            np.testing.assert_allclose(at[0], c.output_max[:3], rtol=0, atol=1e-15)
    finally:
        env.close()


@pytest.mark.parametrize("task", ["robosuite/lift", "libero_object/0"])
def test_a_native_step_makes_no_call_into_robosuites_controller(task, monkeypatch):
    """The compiled goal replaces set_goal: a step calls none of robosuite's controller code, and
    leaves goal_pos and goal_ori where set_goal would have from the step's starting pose."""
    from robosuite.controllers import osc
    from robosuite.controllers.base_controller import Controller

    env = make_env(task, NATIVE)
    try:
        env.reset(init_state_index=0)
        nat, c = env._native, env.raw.robots[0].controller
        assert nat.goal_fallback is None
        calls = []
        for owner, names in ((osc.OperationalSpaceController, ("set_goal", "run_controller", "reset_goal")),
                             (Controller, ("scale_action", "update")),
                             (osc, ("set_goal_position", "set_goal_orientation", "orientation_error",
                                    "opspace_matrices", "nullspace_torques"))):
            for name in names:
                original = getattr(owner, name)
                monkeypatch.setattr(owner, name, lambda *a, _f=original, _n=name, **k: (calls.append(_n), _f(*a, **k))[1])
        rng = np.random.default_rng(2)
        site = env.raw.robots[0].eef_site_id
        for action in np.concatenate([_random_goal_actions(rng, 40).clip(-1, 1), rng.uniform(-1, 1, (40, 1))], axis=1):
            data = env.raw.sim.data
            ee_pos, ee_ori = np.array(data.site_xpos[site]), np.array(data.site_xmat[site]).reshape(3, 3)
            previous = np.array(c.goal_ori)
            want_pos, want_ori = _robosuite_goal(c, action[:6], ee_pos, ee_ori, previous)
            c.goal_ori = previous
            calls.clear()
            env.step(action)
            assert calls == []
            np.testing.assert_allclose(c.goal_pos, want_pos, rtol=0, atol=1e-12)
            np.testing.assert_allclose(c.goal_ori, want_ori, rtol=0, atol=1e-12)
            assert c.goal_ori is not nat._goal_ori and c.goal_pos is not nat._goal_pos
    finally:
        env.close()


def _limited(env, position: bool, orientation: bool) -> None:
    """Position limits 2 cm around the gripper's start, and/or a yaw sector of +-0.1 rad around it."""
    c = env.raw.robots[0].controller
    if position:
        c.position_limits = np.stack([c.ee_pos - 0.02, c.ee_pos + 0.02])
    if orientation:
        import robosuite.utils.transform_utils as T

        euler = T.mat2euler(c.ee_ori_mat.astype(np.float32))  # float64 input raises under numpy 2
        c.orientation_limits = np.array([[-np.pi, -np.pi, euler[2] - 0.1], [np.pi, np.pi, euler[2] + 0.1]])


@pytest.mark.parametrize("position, orientation", [(True, False), (False, True)])
def test_limits_fall_back_to_robosuites_set_goal(position, orientation):
    """With position or orientation limits the goal is robosuite's (clipped) set_goal, on both
    paths alike; limits set after bind() are honoured from the next step on. (robosuite 1.4's
    orientation clipping calls mat2euler, which raises under numpy 2: then both paths raise.)"""
    from robosuite.controllers.osc import OperationalSpaceController

    rng = np.random.default_rng(4)
    actions = np.concatenate([rng.uniform(-1, 1, (60, 6)), np.ones((60, 1))], axis=1)
    outcomes = {}
    for name, config in (("reference", REFERENCE), ("native", NATIVE)):
        env = make_env("robosuite/lift", config)
        try:
            env.reset(init_state_index=0)
            _limited(env, position, orientation)
            c = env.raw.robots[0].controller
            calls = []
            c.set_goal = lambda action, _f=OperationalSpaceController.set_goal.__get__(c): (calls.append(1), _f(action))[1]
            goals, positions = [], []
            try:
                for action in actions:
                    env.step(action)
                    goals.append(np.array(c.goal_pos))
                    positions.append(_positions(env))
                outcomes[name] = (np.array(positions), np.array(goals))
            except ValueError as exc:
                outcomes[name] = str(exc)
            assert len(calls) == len(positions) + isinstance(outcomes[name], str)  # set_goal ran every step
            if name == "native":
                del c.set_goal
                env._native.bind()
                assert env._native.goal_fallback == "position or orientation limits"
        finally:
            env.close()
    if isinstance(outcomes["reference"], str):
        assert outcomes["native"] == outcomes["reference"]
        return
    (native_pos, native_goals), (ref_pos, ref_goals) = outcomes["native"], outcomes["reference"]
    np.testing.assert_allclose(native_pos, ref_pos, rtol=0, atol=1e-6)
    np.testing.assert_allclose(native_goals, ref_goals, rtol=0, atol=1e-6)
    if position:  # the limits bind: goals sit on the box's faces
        limits = c.position_limits
        assert np.all((native_goals >= limits[0]) & (native_goals <= limits[1]))
        assert np.mean(np.isclose(native_goals, limits[0], rtol=0, atol=1e-12)
                       | np.isclose(native_goals, limits[1], rtol=0, atol=1e-12)) > 0.3


def test_absolute_inputs_and_overrides_fall_back_to_robosuites_set_goal():
    """Absolute (non-delta) pose inputs and an overridden set_goal run robosuite's set_goal."""
    import robosuite.utils.transform_utils as T
    from robosuite.controllers.osc import OperationalSpaceController

    env = make_env("robosuite/lift", NATIVE)
    try:
        env.reset(init_state_index=0)
        nat, c = env._native, env.raw.robots[0].controller
        c.use_delta = False
        nat.bind()
        assert nat.goal_fallback == "absolute (non-delta) inputs"
        site = env.raw.robots[0].eef_site_id
        start = np.array(env.raw.sim.data.site_xpos[site])
        for k in range(10):
            action = np.concatenate([start + [0.01 * k, 0, -0.005 * k], [0.1, -0.2, 0.05], [1.0]])
            env.step(action)
            action = np.clip(action, -1, 1)  # as SimEnv.step clips it
            assert c.goal_pos.tobytes() == action[:3].tobytes()
            np.testing.assert_array_equal(c.goal_ori, T.quat2mat(T.axisangle2quat(action[3:6])))
        assert np.linalg.norm(env.raw.sim.data.site_xpos[site] - start) > 0.02  # it moves toward the goal

        c.use_delta = True
        calls = []
        c.set_goal = lambda action, _f=OperationalSpaceController.set_goal.__get__(c): (calls.append(1), _f(action))[1]
        nat.bind()
        assert nat.goal_fallback == "an overridden set_goal, scale_action or update"
        env.step(np.array([0.1, 0, 0, 0, 0, 0.1, -1.0]))
        assert calls == [1]
        del c.set_goal
        nat.bind()
        assert nat.goal_fallback is None
    finally:
        env.close()
