"""Privileged simulator state: ground truth that scripted experts and the state critic may read.

The policy never sees this; it receives only ``obs``. Everything here reads the live simulator
through ``env.raw`` at call time, because robosuite rebuilds ``sim`` on every hard reset and
handles kept across a reset silently return stale data.
"""

from __future__ import annotations

import numpy as np

from agentic_vla.envs.sim_env import eef_position, finger_qpos


class PrivilegedState:
    def __init__(self, env) -> None:
        self.env = env

    @property
    def raw(self):
        return self.env.raw

    @property
    def sim(self):
        return self.env.raw.sim

    # ------------------------------------------------------------------ robot
    def eef_pos(self) -> np.ndarray:
        return eef_position(self.raw)

    def eef_quat(self) -> np.ndarray:
        """Orientation (xyzw) of the grip-site frame, which the experts steer by; ``obs["proprio"]``
        carries the eef body's quaternion instead, as robosuite's ``robot0_eef_quat`` does."""
        from robosuite.utils.transform_utils import mat2quat
        robot = self.raw.robots[0]
        return np.asarray(mat2quat(np.array(self.sim.data.site_xmat[robot.eef_site_id]).reshape(3, 3)))

    def gripper_qpos(self) -> np.ndarray:
        return finger_qpos(self.raw)

    # ------------------------------------------------------------------ objects
    def _ref(self, name: str):
        for obj in self.env.objects:
            if name in (obj.name, obj.raw_name):
                return obj
        raise KeyError(f"no object {name!r} in {self.env.task.name}; objects: {list(self.env.object_names)}")

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion xyzw) of a named object (human or simulator name)."""
        return self._ref(name).pose(self.raw)

    def object_pos(self, name: str) -> np.ndarray:
        return self.object_pose(name)[0]

    def object_model(self, name: str):
        ref = self._ref(name)
        if ref.model is None:
            raise KeyError(f"{name!r} is a fixed point, not a simulated object")
        return ref.model(self.raw)

    def is_grasped(self, name: str) -> bool:
        """robosuite's own grasp check: both finger pads touch the object."""
        gripper = self.raw.robots[0].gripper
        return bool(self.raw._check_grasp(gripper=gripper, object_geoms=self.object_model(name)))

    def in_contact(self, name_a: str, name_b: str) -> bool:
        return bool(self.raw.check_contact(self.object_model(name_a), self.object_model(name_b)))

    def gripper_touches(self, name: str) -> bool:
        return bool(self.raw.check_contact(self.raw.robots[0].gripper, self.object_model(name)))

    # ------------------------------------------------------------------ articulations
    def joint_qpos(self, joint_name: str) -> float:
        """Position of a hinge or slide joint (drawers, stove knobs, microwave and robosuite doors)."""
        addr = self.sim.model.get_joint_qpos_addr(joint_name)
        return float(self.sim.data.qpos[addr])

    def joint_names(self) -> list[str]:
        return [self.sim.model.joint_id2name(i) for i in range(self.sim.model.njnt)]

    def site_pos(self, site_name: str) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.sim.model.site_name2id(site_name)])

    # ------------------------------------------------------------------ LIBERO goals
    def goal_predicates(self) -> list[list[str]]:
        """LIBERO's BDDL goal, e.g. [['on', 'akita_black_bowl_1', 'plate_1']]; [] for robosuite tasks."""
        return [list(p) for p in self.env.task.metadata.get("goal", [])]

    def eval_predicate(self, predicate: list[str]) -> bool:
        """Evaluate one LIBERO predicate (e.g. ['open', 'wooden_cabinet_1_top_region'])."""
        if not hasattr(self.raw, "_eval_predicate"):
            raise RuntimeError(f"{self.env.task.name} is not a LIBERO task: it has no BDDL predicates")
        return bool(self.raw._eval_predicate(list(predicate)))
