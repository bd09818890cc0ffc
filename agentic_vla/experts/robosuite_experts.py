"""Scripted experts for robosuite's single-arm tasks (Lift, Stack, PickPlace*, NutAssembly*, Door).

Every pick-and-place task is one plan, ``_pick_and_place``, parameterised by what to grasp,
where the grasped object must go and how high above that spot it is let go; geometry (grasp
height, which way the fingers close) comes from the object's collision boxes, not per-task numbers.
The door is its own plan: grasp the lever from the front, swing it down about its axis to free
the latch, then swing the door open about its hinge.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from agentic_vla.envs.base import TaskSpec
from agentic_vla.experts.primitives import (
    CLOSE, OPEN, Context, Hold, MoveTo, Phase, RotateZ, SetHeading, TurnAbout, TurnTo, WaypointExpert, centre_grasp,
    fingers_along, grip_axis, mat_to_rotvec, object_box, on_object, pick, place, yaw_of,
)


def _pick_and_place(obj: str, goal: Callable[[Context], np.ndarray] | None, release_above: float = 0.0,
                    lift: float = 0.12, hover: float = 0.08, align: Callable[[Context], float] | None = None,
                    grasp_site: str | None = None) -> Callable[[Context], list[Phase]]:
    """Plan: turn the fingers across the object's thin side, pick it, carry it to ``goal``, release.

    ``goal(ctx)`` is where the object's body origin should end up; ``goal=None`` only picks and
    lifts (Lift). ``align(ctx)`` optionally returns a wrist turn (radians) made after the lift so
    the object's faces match the target's (nut on peg). ``grasp_site`` grasps a named site (a
    handle) instead of the middle of the object's box.
    """

    def plan(ctx: Context) -> list[Phase]:
        box = object_box(ctx, obj)
        if grasp_site is None:
            axis = lambda yaw: grip_axis(box, yaw)  # noqa: E731
            grasp = centre_grasp(ctx, obj)
        else:
            # Nut handles stick out along the body x axis and are thinner across it: close along body y.
            axis = lambda yaw: box.rot[:2, 1]  # noqa: E731
            grasp = on_object(obj, ctx.priv.object_pos(grasp_site) - ctx.priv.object_pos(obj))
        phases: list[Phase] = [
            SetHeading("orient", lambda c: fingers_along(axis(yaw_of(c.target_rot)), yaw_of(c.target_rot))),
            *pick(obj, grasp, lift=lift),
        ]
        if align is not None:
            phases.append(_AlignYaw("align", align))
        if goal is not None:
            phases += place(obj, goal, hover=hover, release_above=release_above)
        return phases

    return plan


class _AlignYaw(RotateZ):
    """RotateZ by an angle computed when the phase starts (the held object's current misalignment)."""

    def __init__(self, name: str, angle_fn: Callable[[Context], float]) -> None:
        super().__init__(name, 0.0, gripper=CLOSE, max_steps=50)
        self.angle_fn = angle_fn

    def start(self, ctx: Context) -> None:
        self.angle = self.angle_fn(ctx)
        super().start(ctx)


# ---------------------------------------------------------------------- per-task goals
def _stack_goal(ctx: Context) -> np.ndarray:
    top = object_box(ctx, "green cube").top
    half_red = object_box(ctx, "red cube").half[2]
    return np.r_[ctx.priv.object_pos("green cube")[:2], top + half_red + 0.004]


def _bin_goal(obj: str) -> Callable[[Context], np.ndarray]:
    """The compartment's centre pulled toward the robot by half the room the object has there.

    The far compartments' centres lie at the Panda's reach limit (the arm stalled ~5 cm short of
    the can's), so the goal moves toward the robot; but only halfway to the nearest point that
    keeps the object inside (with 1.5 cm to spare), so that a policy copying the demos lands
    centimetres from a wall, not on it (version 4 went all the way: BC bases left the bread on the
    bin's wall).
    """

    def goal(ctx: Context) -> np.ndarray:
        raw = ctx.env.raw
        centre = ctx.priv.object_pos(f"{obj} compartment")  # the compartment's floor centre
        box = object_box(ctx, obj)
        room = raw.bin_size[:2] / 4 - (box.horizontal_axes()[3] + 0.015)
        toward_robot = np.asarray(raw.robots[0].base_pos)[:2] - centre[:2]
        xy = centre[:2] + 0.5 * np.clip(toward_robot, -room, room)
        z = centre[2] + (ctx.priv.object_pos(obj)[2] - box.bottom)
        return np.array([xy[0], xy[1], z])

    return goal


def _peg_goal(label: str) -> Callable[[Context], np.ndarray]:
    def goal(ctx: Context) -> np.ndarray:
        # The nut counts as on the peg once its origin is below table + 5 cm; peg tops are ~13 cm up.
        peg = ctx.priv.object_pos(f"{label} peg")
        return np.array([peg[0], peg[1], ctx.env.raw.table_offset[2] + 0.012])
    return goal


def _handle_toward_robot(label: str) -> Callable[[Context], float]:
    """Wrist turn that points the held nut's handle toward the robot, or square to the side.

    The pegs stand near the Panda's reach limit: with the handle pointing away, the hand would
    have to be 6 cm beyond the peg, and the arm stalled there. Of the headings toward the robot
    or square to either side, the nearest is taken (at most a quarter turn; half turns stalled
    the wrist). All three are multiples of 90 deg from the axis-aligned pegs, which squares a
    square nut with its peg, since the handle runs along the nut's x axis.
    """

    def angle(ctx: Context) -> float:
        handle_yaw = yaw_of(object_box(ctx, f"{label} nut").rot)
        toward = np.asarray(ctx.env.raw.robots[0].base_pos)[:2] - ctx.priv.object_pos(f"{label} peg")[:2]
        toward_yaw = np.round(np.arctan2(toward[1], toward[0]) / (np.pi / 2)) * (np.pi / 2)
        turns = [(toward_yaw + k * np.pi / 2 - handle_yaw + np.pi) % (2 * np.pi) - np.pi for k in (-1, 0, 1)]
        return float(min(turns, key=abs))

    return angle


def _door_plan(ctx: Context) -> list[Phase]:
    """Grasp the lever from the front, swing it down about its axis (unlatching), swing the door open.

    The lever is a horizontal bar 8 cm in front of the panel; a hand pointing down cannot
    straddle its 3 cm thickness (the hand is wider than that stand-off), so the gripper turns to
    point at the door and closes on the lever's 4 cm height, fingers vertical. Both the lever
    and the door are then moved along their own circles (``TurnAbout`` about each joint).
    """
    raw = ctx.env.raw
    latch_pivot, latch_axis = _joint_frame(raw, "Door_latch_joint")
    hinge_pivot, hinge_axis = _joint_frame(raw, "Door_hinge")
    lever_end = ctx.priv.object_pos("door handle")
    # Out of the door, on the lever's side; and along the lever, from its axis to its end.
    out = latch_axis * np.sign(latch_axis @ (lever_end - hinge_pivot) or 1.0)
    out = np.array([out[0], out[1], 0.0]) / np.linalg.norm(out[:2])
    along = lever_end - latch_pivot
    along -= (along @ out) * out
    along /= np.linalg.norm(along)
    grasp = lever_end - 0.02 * along
    # Approach axis into the door, fingers vertical: up or down, whichever is the smaller turn.
    facings = [np.stack([f, np.cross(-out, f), -out], axis=1) for f in (np.array([0.0, 0.0, s]) for s in (1.0, -1.0))]
    facing = min(facings, key=lambda r: np.linalg.norm(mat_to_rotvec(r @ ctx.target_rot.T)))
    # Turn signs: the lever's end must go down, the handle must come out of the door.
    lever_down = np.sign(np.cross(out, along)[2]) * -1.0 or 1.0
    door_out = np.sign(np.cross(hinge_axis, grasp - hinge_pivot) @ out) or 1.0
    return [
        TurnTo("face_door", lambda c: facing),
        MoveTo("hover", grasp + 0.10 * out, OPEN, tol=0.012, max_steps=80),
        MoveTo("reach", grasp + 0.005 * out, OPEN, tol=0.008, max_steps=40),
        Hold("close", 12, CLOSE),
        TurnAbout("unlatch", out * lever_down, 1.2, pivot=latch_pivot, rate=0.06, max_steps=40,
                  until=lambda c: c.priv.joint_qpos("Door_latch_joint") > 1.1),
        TurnAbout("open", hinge_axis * door_out, 0.45, pivot=hinge_pivot, rate=0.02, max_steps=60,
                  until=lambda c: c.priv.joint_qpos("Door_hinge") > 0.33),
    ]


def _joint_frame(raw, joint: str) -> tuple[np.ndarray, np.ndarray]:
    """A joint's anchor point and unit axis in world coordinates."""
    j = raw.sim.model.joint_name2id(joint)
    return np.array(raw.sim.data.xanchor[j]), np.array(raw.sim.data.xaxis[j])


_PLANS: dict[str, Callable[[Context], list[Phase]]] = {
    "lift": _pick_and_place("cube", None, lift=0.10),
    "stack": _pick_and_place("red cube", _stack_goal, lift=0.08),
    # Let go 5 cm above the compartment floor: dropping clears the bin walls' friction, and a policy
    # that lowers a little further than its demos still opens before the fingertips reach the floor
    # (at 3 cm, BC bases pressed the bread to the floor, gripping, until the episode ended).
    **{f"pick_place_{key}": _pick_and_place(label, _bin_goal(label), release_above=0.05, lift=0.15)
       for key, label in (("milk", "milk carton"), ("bread", "bread"), ("cereal", "cereal box"), ("can", "soda can"))},
    # Hover 20 cm above the goal: the nut must clear the peg top (13 cm above the table) despite sag.
    **{f"nut_assembly_{label}": _pick_and_place(f"{label} nut", _peg_goal(label), lift=0.2, hover=0.2,
                                                align=_handle_toward_robot(label), grasp_site=f"{label} nut handle")
       for label in ("square", "round")},
    "door": _door_plan,
}


def make_expert(spec: TaskSpec) -> WaypointExpert | None:
    short = spec.name.split("/", 1)[1]
    plan = _PLANS.get(short)
    return None if plan is None else WaypointExpert(plan, name=f"robosuite/{short}")
