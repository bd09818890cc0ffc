"""``SimEnv``: the Gymnasium-style wrapper shared by robosuite's tasks and LIBERO's.

Both families are robosuite scenes driven by the same OSC_POSE controller, so one class turns a
robosuite environment into the contract of ``agentic_vla.envs.base``; the family-specific parts
(how to build the scene, where the objects are, how an initial state is chosen) are passed in.
"""

from __future__ import annotations

import gc
import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from agentic_vla.envs.base import NOOP_ACTION, OBJECT_POSE_DIM, EnvConfig, TaskSpec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObjectRef:
    """One row of ``object_poses``: a human name and how to read its pose from the raw env.

    ``pose`` returns (position (3,), quaternion xyzw (4,)) from the robosuite env; ``model``
    returns the robosuite ``MujocoObject`` (for grasp and contact checks) or None for fixed points.
    """

    name: str
    raw_name: str
    pose: Callable[[Any], tuple[np.ndarray, np.ndarray]]
    model: Callable[[Any], Any] | None = None


def body_pose(body_name: str) -> Callable[[Any], tuple[np.ndarray, np.ndarray]]:
    def read(raw) -> tuple[np.ndarray, np.ndarray]:
        body_id = raw.sim.model.body_name2id(body_name)
        wxyz = raw.sim.data.body_xquat[body_id]
        return np.array(raw.sim.data.body_xpos[body_id]), np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])
    read.body_name = body_name  # lets SimEnv read every body row at once
    return read


def site_pose(site_name: str) -> Callable[[Any], tuple[np.ndarray, np.ndarray]]:
    def read(raw) -> tuple[np.ndarray, np.ndarray]:
        site_id = raw.sim.model.site_name2id(site_name)
        xmat = np.array(raw.sim.data.site_xmat[site_id]).reshape(3, 3)
        return np.array(raw.sim.data.site_xpos[site_id]), _mat_to_quat_xyzw(xmat)
    return read


def fixed_point(position: np.ndarray) -> Callable[[Any], tuple[np.ndarray, np.ndarray]]:
    position = np.asarray(position, dtype=np.float64)
    return lambda raw: (position.copy(), np.array([0.0, 0.0, 0.0, 1.0]))


def eef_position(raw) -> np.ndarray:
    """The gripper's grip-site position, read live from the simulator."""
    return np.array(raw.sim.data.site_xpos[raw.robots[0].eef_site_id])


def finger_qpos(raw) -> np.ndarray:
    robot = raw.robots[0]
    return np.array([raw.sim.data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes])


def _mat_to_quat_xyzw(m: np.ndarray) -> np.ndarray:
    from robosuite.utils.transform_utils import mat2quat  # xyzw
    return np.asarray(mat2quat(m))


def _quat_mul_xyzw_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a * b[i] of xyzw quaternions for every row of ``b`` (n, 4)."""
    ax, ay, az, aw = a
    left = np.array([[aw, -az, ay, ax],  # a * b = L(a) @ b, one matrix product for all rows
                     [az, aw, -ax, ay],
                     [-ay, ax, aw, az],
                     [-ax, -ay, -az, aw]])
    return b @ left.T


def _quat_conj_xyzw(q: np.ndarray) -> np.ndarray:
    return np.array([-q[0], -q[1], -q[2], q[3]])


# L(conj(q)) of _quat_mul_xyzw_rows as signed entries of q: negations are exact, so the matrix
# (and the product) is the same to the bit, without building it element by element.
_CONJ_LEFT_INDEX = np.array([[3, 2, 1, 0], [2, 3, 0, 1], [1, 0, 3, 2], [0, 1, 2, 3]])
_CONJ_LEFT_SIGN = np.array([[1.0, 1.0, -1.0, -1.0], [-1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, -1.0],
                            [1.0, 1.0, 1.0, 1.0]])


def _relative_quats_xyzw(q: np.ndarray, b: np.ndarray) -> np.ndarray:
    """conj(q) * b[i] for every row of ``b`` (n, 4): ``_quat_mul_xyzw_rows(_quat_conj_xyzw(q), b)``."""
    return b @ (q[_CONJ_LEFT_INDEX] * _CONJ_LEFT_SIGN).T


def fast_render_xml(xml: str) -> str:
    """Turn MSAA and shadows off in a scene's MJCF: CPU rendering cost is per frame, and these two
    dominate it (PLATFORM.md: ~47 ms -> ~13 ms per frame with MSAA off)."""
    root = ET.fromstring(xml)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", "0")
    quality.set("shadowsize", "0")
    return ET.tostring(root, encoding="unicode")


class _YoungGC:
    """Stands in for the ``gc`` module inside robosuite's ``binding_utils``: ``collect`` collects
    the youngest generation only. robosuite's ``MjSim.free`` ends in a full ``gc.collect()`` on
    every hard reset and close, which scans the whole heap: ~0.6 s in a process that holds torch
    and Prefect, most of a robosuite task's reset. A reset's old sim is in no reference cycle (it
    goes by reference count: ``tests/envs/test_envs.py`` counts the sims alive across resets); a
    closed environment's objects that are in cycles wait for Python's next full collection."""

    def collect(self, generation: int = 2) -> int:
        return gc.collect(0)

    def __getattr__(self, name: str):
        return getattr(gc, name)


def _cheap_sim_free() -> None:
    import robosuite.utils.binding_utils as binding

    if not isinstance(binding.gc, _YoungGC):
        binding.gc = _YoungGC()


_WXYZ_TO_XYZW = np.array([1, 2, 3, 0])


class _ObservationReaders:
    """Ids and array views ``SimEnv._observation`` reads, for one built sim: MuJoCo's arrays are
    views of the mjData's buffers, valid as long as it lives, and the ids belong to its model."""

    def __init__(self, raw: Any, objects: list[ObjectRef]) -> None:
        model, self.data = raw.sim.model, raw.sim.data._data
        rows = [i for i, o in enumerate(objects) if hasattr(o.pose, "body_name")]
        self.rows = np.array(rows, dtype=np.int64)
        self.ids = np.array([model.body_name2id(objects[i].pose.body_name) for i in rows], dtype=np.int64)
        self.other_rows = [i for i in range(len(objects)) if i not in rows]  # read by their own pose()
        self.all_bodies = not self.other_rows
        robot = raw.robots[0]
        self.eef_site, self.eef_body = robot.eef_site_id, model.body_name2id(robot.robot_model.eef_name)
        self.finger_index = np.array(robot._ref_gripper_joint_pos_indexes, dtype=np.int64)
        d = self.data
        self.site_xpos, self.body_xpos, self.body_xquat, self.qpos = d.site_xpos, d.xpos, d.xquat, d.qpos


class SimEnv:
    """A robosuite or LIBERO scene behind the project's environment contract."""

    def __init__(
        self,
        task: TaskSpec,
        config: EnvConfig,
        raw_env: Any,
        objects: list[ObjectRef],
        *,
        init_states: np.ndarray | None = None,
        success_fn: Callable[[Any], bool] | None = None,
        after_state_restore: Callable[[Any], None] | None = None,
        handle: Any = None,
        soft_reset: bool = False,
        sampled_states_from: int | None = None,
        sampled_joint_noise: Callable[[bool], None] | None = None,
    ) -> None:
        _cheap_sim_free()
        self.task = task
        self.config = config
        self.raw = raw_env  # the robosuite environment (for LIBERO: ControlEnv.env)
        self.handle = handle if handle is not None else raw_env  # what close() releases
        self.objects = objects
        self.object_names = tuple(o.name for o in objects)
        self.init_states = init_states
        # With fixed initial states, indices from here on draw a fresh placement (the seed is the index).
        self.sampled_states_from = sampled_states_from
        self._sampled_joint_noise = sampled_joint_noise  # switches the robot's reset noise on and off
        self._success_fn = success_fn or (lambda raw: bool(raw._check_success()))
        self._after_state_restore = after_state_restore
        self.max_steps = config.max_steps or task.max_steps
        self.steps = 0
        self._raw_obs: dict | None = None
        if config.use_camera and config.fast_render:
            # Applies from the next (hard) reset on, which rebuilds the sim and its render context.
            self.raw._xml_processor = fast_render_xml
        # Soft resets only where they reproduce the hard reset's scenes (LIBERO: the init state
        # overwrites the whole MuJoCo state); robosuite tasks draw placements differently after one.
        self._soft_reset = soft_reset and config.fast_reset
        self._hard_reset_done = False
        self._native = None
        self._obs_readers: _ObservationReaders | None = None
        self.control = config.control
        if config.control == "native":
            from agentic_vla.envs import native
            ok, why = native.available()
            if not ok:
                log.warning("native control unavailable (%s); %s steps with robosuite's Python controller",
                            why, task.name)
                self.control = "robosuite"

    # ------------------------------------------------------------------ gym-style API
    def reset(self, *, init_state_index: int | None = None, seed: int | None = None,
              init_state: np.ndarray | None = None) -> tuple[dict, dict]:
        """Reset to a reproducible initial state.

        ``init_state_index`` picks one of LIBERO's fixed initial states (or, for robosuite tasks,
        the placement drawn with that seed); for LIBERO, an index of ``sampled_states_from`` or more
        is a fresh placement drawn by LIBERO's own reset with that seed (``info["sampled"]``).
        ``init_state`` restores a flattened MuJoCo state (``get_state()``) exactly, with no settling
        steps, which is how a GRPO group shares one initial state.
        """
        index = init_state_index if init_state_index is not None else seed
        sampled = False
        if self.init_states is not None and index is not None:
            n = len(self.init_states)
            sampled = self.sampled_states_from is not None and index >= self.sampled_states_from
            if not (sampled or 0 <= index < n):
                extra = f" (or >= {self.sampled_states_from} for a sampled placement)" if self.sampled_states_from else ""
                raise IndexError(f"{self.task.name} has {n} initial states; init_state_index must lie in "
                                 f"[0, {n - 1}]{extra}")
        # robosuite's and LIBERO's placement samplers and joint noise draw from numpy's global RNG.
        if index is not None:
            np.random.seed(index)
        if sampled and init_state is None:
            self._reset_sampled()
            self.steps = 0
            return self._observation(), {"init_state_index": index, "sampled": True, "success": self.check_success()}
        self._raw_obs = self._reset_raw()
        state = init_state
        if state is None and self.init_states is not None:
            state = self.init_states[index or 0]
        if state is not None:
            self._restore(np.asarray(state, dtype=np.float64))  # refreshes the controller too
        else:
            # robosuite's controller caches its Jacobian and mass matrix when it is built, before the
            # gripper's fingers are placed, and the first step after a reset would use that cache.
            for robot in getattr(self.raw, "robots", ()):
                robot.controller.update(force=True)
        if init_state is None:
            # An explicit state was captured from a settled scene and is restored exactly as is.
            for _ in range(self.config.settle_steps):
                self._advance(NOOP_ACTION)
        self.steps = 0
        return self._observation(), {"init_state_index": index, "sampled": False, "success": self.check_success()}

    def _reset_sampled(self, attempts: int = 10, max_shift: float = 0.3) -> None:
        """A fresh placement from the seeded global RNG: the state LIBERO's reset draws, restored
        and settled exactly like a fixed initial state (LIBERO's set_init_state path). Objects are
        dropped from a few cm up; where one lands on another and is thrown more than ``max_shift``
        across the table, off it as a rule (the fixed states' own settling shifts stay under about
        15 cm), the scene is drawn again from the same RNG stream, so a seed still gives one scene."""
        for _ in range(attempts):
            if self._sampled_joint_noise is not None:
                self._sampled_joint_noise(True)
            try:
                self._raw_obs = self._reset_raw()
            finally:
                if self._sampled_joint_noise is not None:
                    self._sampled_joint_noise(False)
            self._restore(self.get_state())
            before = self._movable_positions()
            for _ in range(self.config.settle_steps):
                self._advance(NOOP_ACTION)
            shift = np.linalg.norm((self._movable_positions() - before)[:, :2], axis=1)  # the drop is in z
            if not len(shift) or shift.max() <= max_shift:
                return
        log.warning("%s: every one of %d sampled placements threw an object; using the last",
                    self.task.name, attempts)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if action.shape != (7,):
            raise ValueError(f"actions are 7-dim OSC_POSE deltas, got shape {action.shape}")
        self._advance(action)
        self.steps += 1
        success = self.check_success()
        truncated = (not success) and self.steps >= self.max_steps
        info = {"success": success, "steps": self.steps}
        return self._observation(), float(success), success, truncated, info

    def check_success(self) -> bool:
        return bool(self._success_fn(self.raw))

    def get_state(self) -> np.ndarray:
        return np.array(self.raw.sim.get_state().flatten())

    def set_state(self, state: np.ndarray) -> dict:
        """Restore a flattened state mid-episode (e.g. to branch rollouts) and return its observation."""
        self._restore(np.asarray(state, dtype=np.float64))
        return self._observation()

    def render(self, camera: str = "agentview", size: int | None = None) -> np.ndarray:
        """An upright RGB frame from the offscreen renderer (camera mode only)."""
        if not self.config.use_camera:
            raise RuntimeError("render() needs EnvConfig(obs_mode='camera'): lowdim envs build no renderer")
        size = size or self.config.image_size
        frame = self.raw.sim.render(camera_name=camera, width=size, height=size)
        return np.ascontiguousarray(frame[::-1])

    def close(self) -> None:
        try:
            self.handle.close()
        except Exception:  # robosuite's EGL teardown raises harmlessly at exit
            pass

    @property
    def privileged(self):
        """Simulator ground truth for experts and state critics (never for the policy)."""
        from agentic_vla.envs.privileged import PrivilegedState
        return PrivilegedState(self)

    # ------------------------------------------------------------------ internals
    def _advance(self, action: np.ndarray) -> None:
        """One control step of the simulation, leaving poses and contacts current (the native step
        leaves forces and accelerations at the last substep's; robosuite's path forwards fully)."""
        if self._native is not None:
            self._native.step(action)
            return
        self._raw_obs, _reward, _, _ = self.raw.step(action)
        # mj_step leaves body poses at the kinematics of the last substep's start; recompute them
        # so that object_poses always match get_state() (and a restored state's observation).
        self.raw.sim.forward()

    def _reset_raw(self, attempts: int = 20) -> dict:
        from robosuite.utils.errors import RandomizationError

        if self._soft_reset and self._hard_reset_done:
            self.raw.hard_reset = False
            # A hard reset builds a new gripper whose ramp starts at zero; a soft one keeps the old.
            for robot in self.raw.robots:
                if getattr(robot, "gripper", None) is not None:
                    robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        # Object placement can fail when samplers collide; robosuite and LIBERO both simply redraw.
        for attempt in range(attempts):
            try:
                obs = self.raw.reset()
                break
            except RandomizationError:
                if attempt == attempts - 1:
                    raise
        self._hard_reset_done = True
        if self.control == "native":
            from agentic_vla.envs.native import NativeOSC
            # A reset may rebuild the sim and always rebuilds the controller: bind to the new ones.
            if self._native is None:
                self._native = NativeOSC(self.raw)
            else:
                self._native.bind()
        return obs

    def _restore(self, state: np.ndarray) -> None:
        if self._native is not None:
            self._native.invalidate()
        self.raw.sim.set_state_from_flattened(state)
        self.raw.sim.forward()
        if self._after_state_restore is not None:
            self._after_state_restore(self.raw)
        # robosuite's OSC controller keeps the pose and goal of the state it was in before: after a
        # mid-episode restore, zero actions drifted the gripper 12 cm toward that stale goal (Lift).
        for robot in getattr(self.raw, "robots", ()):
            controller = getattr(robot, "controller", None)
            if controller is not None:
                controller.update(force=True)
                controller.reset_goal()
        if self._native is None:
            self.raw._update_observables(force=True)
            self._raw_obs = self.raw._get_observations(force_update=True)

    def _movable_positions(self) -> np.ndarray:
        """World positions (n, 3) of the scene's movable objects (LIBERO's ``objects_dict``)."""
        model, data = self.raw.sim.model, self.raw.sim.data
        ids = [model.body_name2id(o.root_body) for o in getattr(self.raw, "objects_dict", {}).values()]
        return np.array(data.body_xpos[ids]).reshape(-1, 3)

    def _readers(self) -> "_ObservationReaders":
        """What ``_observation`` reads, looked up once per built sim (a hard reset builds a new one)."""
        data = self.raw.sim.data._data
        if self._obs_readers is None or self._obs_readers.data is not data:
            self._obs_readers = _ObservationReaders(self.raw, self.objects)
        return self._obs_readers

    def _observation(self) -> dict:
        raw = self._raw_obs
        # Read the robot from the simulator rather than robosuite's observables, which were
        # computed before the forward() in step(): proprio and object poses share one instant.
        r = self._readers()
        eef_pos = r.site_xpos[r.eef_site].copy()
        eef_quat = r.body_xquat[r.eef_body, _WXYZ_TO_XYZW]
        gripper = r.qpos[r.finger_index]
        if r.all_bodies:
            pos = r.body_xpos[r.ids]
            quat = r.body_xquat[r.ids[:, None], _WXYZ_TO_XYZW]
        else:
            n = len(self.objects)
            pos, quat = np.zeros((n, 3)), np.zeros((n, 4))
            if len(r.rows):
                pos[r.rows] = r.body_xpos[r.ids]
                quat[r.rows] = r.body_xquat[r.ids[:, None], _WXYZ_TO_XYZW]
            for i in r.other_rows:
                pos[i], quat[i] = self.objects[i].pose(self.raw)
        poses = np.empty((len(self.objects), OBJECT_POSE_DIM), dtype=np.float32)
        poses[:, 0:3] = pos
        poses[:, 3:7] = quat
        poses[:, 7:10] = pos - eef_pos
        poses[:, 10:14] = _relative_quats_xyzw(eef_quat, quat)
        obs = {
            "proprio": np.concatenate([eef_pos, eef_quat, gripper]).astype(np.float32),
            "object_poses": poses,
        }
        if self.config.use_camera:
            for cam in self.config.cameras:
                if self._native is not None:
                    # Rendered at the state this observation describes, once per control step.
                    obs[f"{cam}_image"] = self.render(cam)
                else:
                    obs[f"{cam}_image"] = np.ascontiguousarray(raw[f"{cam}_image"][::-1])
        return obs
