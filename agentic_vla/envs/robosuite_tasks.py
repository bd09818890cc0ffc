"""robosuite's single-arm tasks with the instructions a person would give.

All use the Panda arm with the OSC_POSE controller (7-dim end-effector deltas, like LIBERO and
OpenVLA); robosuite 1.4.0's default would be 8-dim joint velocities.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from agentic_vla.envs.base import EnvConfig, TaskSpec
from agentic_vla.envs.sim_env import ObjectRef, SimEnv, body_pose, fixed_point, site_pose


@dataclass(frozen=True)
class _RobosuiteTask:
    short_name: str
    env_name: str
    instruction: str
    max_steps: int
    objects: Callable[[Any], list[ObjectRef]]  # built from the raw env once it exists
    object_names: tuple[str, ...]


def _mujoco_object(attr: str, index: int | None = None):
    def get(raw):
        value = getattr(raw, attr)
        return value[index] if index is not None else value
    return get


def _lift_objects(raw) -> list[ObjectRef]:
    return [ObjectRef("cube", "cube", body_pose(raw.cube.root_body), _mujoco_object("cube"))]


def _stack_objects(raw) -> list[ObjectRef]:
    return [
        ObjectRef("red cube", "cubeA", body_pose(raw.cubeA.root_body), _mujoco_object("cubeA")),
        ObjectRef("green cube", "cubeB", body_pose(raw.cubeB.root_body), _mujoco_object("cubeB")),
    ]


def _pick_place_objects(label: str):
    def build(raw) -> list[ObjectRef]:
        index = raw.object_id
        obj = raw.objects[index]
        target = raw.target_bin_placements[index]
        return [
            ObjectRef(label, obj.name, body_pose(obj.root_body), _mujoco_object("objects", index)),
            ObjectRef(f"{label} compartment", f"bin_{obj.name}", fixed_point(target)),
        ]
    return build


def _nut_objects(label: str, peg_body: str):
    def build(raw) -> list[ObjectRef]:
        index = raw.nut_id
        nut = raw.nuts[index]
        return [
            ObjectRef(f"{label} nut", nut.name, body_pose(nut.root_body), _mujoco_object("nuts", index)),
            ObjectRef(f"{label} nut handle", nut.important_sites["handle"], site_pose(nut.important_sites["handle"])),
            ObjectRef(f"{label} peg", peg_body, body_pose(peg_body)),
        ]
    return build


def _door_objects(raw) -> list[ObjectRef]:
    door = raw.door
    return [
        ObjectRef("door", door.name, body_pose(door.root_body), _mujoco_object("door")),
        ObjectRef("door handle", door.important_sites["handle"], site_pose(door.important_sites["handle"])),
    ]


# Max steps: about 1.5x what the scripted expert needs at 20 Hz, so a policy has room to recover.
ROBOSUITE_TASKS = [
    _RobosuiteTask("lift", "Lift", "lift the cube", 150, _lift_objects, ("cube",)),
    _RobosuiteTask("stack", "Stack", "stack the red cube on top of the green cube", 300, _stack_objects,
                   ("red cube", "green cube")),
    _RobosuiteTask("pick_place_milk", "PickPlaceMilk", "put the milk carton into its compartment of the bin", 300,
                   _pick_place_objects("milk carton"), ("milk carton", "milk carton compartment")),
    _RobosuiteTask("pick_place_bread", "PickPlaceBread", "put the bread into its compartment of the bin", 300,
                   _pick_place_objects("bread"), ("bread", "bread compartment")),
    _RobosuiteTask("pick_place_cereal", "PickPlaceCereal", "put the cereal box into its compartment of the bin", 300,
                   _pick_place_objects("cereal box"), ("cereal box", "cereal box compartment")),
    _RobosuiteTask("pick_place_can", "PickPlaceCan", "put the soda can into its compartment of the bin", 300,
                   _pick_place_objects("soda can"), ("soda can", "soda can compartment")),
    _RobosuiteTask("nut_assembly_square", "NutAssemblySquare", "fit the square nut onto the square peg", 400,
                   _nut_objects("square", "peg1"), ("square nut", "square nut handle", "square peg")),
    _RobosuiteTask("nut_assembly_round", "NutAssemblyRound", "fit the round nut onto the round peg", 400,
                   _nut_objects("round", "peg2"), ("round nut", "round nut handle", "round peg")),
    _RobosuiteTask("door", "Door", "open the door", 300, _door_objects, ("door", "door handle")),
]


def _make_factory(spec: _RobosuiteTask):
    def factory(task: TaskSpec, config: EnvConfig) -> SimEnv:
        import robosuite
        from robosuite import load_controller_config

        raw = robosuite.make(
            spec.env_name,
            robots="Panda",
            controller_configs=load_controller_config(default_controller="OSC_POSE"),
            has_renderer=False,
            has_offscreen_renderer=config.use_camera,
            use_camera_obs=config.use_camera,
            use_object_obs=True,
            camera_names=list(config.cameras),
            camera_heights=config.image_size,
            camera_widths=config.image_size,
            control_freq=20,
            ignore_done=True,  # SimEnv owns episode length
            reward_shaping=False,
        )
        # Object references need the built scene (single-object modes pick the object at build time).
        return SimEnv(task, config, raw, spec.objects(raw))
    return factory


def robosuite_task_specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name=f"robosuite/{spec.short_name}",
            suite="robosuite",
            instruction=spec.instruction,
            max_steps=spec.max_steps,
            object_names=spec.object_names,
            factory=_make_factory(spec),
            metadata={"env_name": spec.env_name},
        )
        for spec in ROBOSUITE_TASKS
    ]
