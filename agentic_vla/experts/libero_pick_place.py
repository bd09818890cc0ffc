"""Scripted experts for libero_object and libero_spatial, planned from the task's BDDL goal.

Every task of both suites has a one-predicate goal: ``['in', obj, '<container>_contain_region']``
(libero_object: grocery item into the basket) or ``['on', obj, target]`` (libero_spatial: a bowl
onto the plate). One planner covers both: pick ``obj``, carry it over the goal, let it go there.
What differs per object comes from its collision box, not from per-task scripts:

- objects narrower than the open hand (8 cm) are grasped in the middle, across their thin side;
- wider ones (the 10.7 cm bowls) are grasped by the rim, one finger inside, on the side farthest
  from the other objects.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from agentic_vla.envs.base import TaskSpec
from agentic_vla.experts.primitives import (
    Context, Phase, SetHeading, WaypointExpert, centre_grasp, fingers_along, object_box, on_object, pick,
    place, yaw_of,
)

SUITES = ("libero_object", "libero_spatial")
HAND_OPENING = 0.08  # distance between the open finger pads
RIM_DEPTH = 0.015  # how far below a rim the finger tips close
TRANSIT_CLEARANCE = 0.04  # gap kept between a carried object and the top of what it passes over


def _rim_grasp(ctx: Context, obj: str) -> tuple[Callable[[Context], np.ndarray], np.ndarray]:
    """Grasp point on the rim of a wide open object (bowl), and the finger axis to use there.

    The fingers keep their current heading (no wrist turn); of the two rim points on that
    axis, the one farther from every other object is taken, so the outer finger has room.
    """
    box = object_box(ctx, obj)
    rot = ctx.target_rot
    axis = np.array([rot[0, 0], rot[1, 0], 0.0])
    axis /= np.linalg.norm(axis)
    radius = float(box.half[:2].max())
    others = [ctx.priv.object_pos(n)[:2] for n in ctx.env.object_names if n != obj and not _is_fixture(ctx, n)]

    def clearance(point: np.ndarray) -> float:
        return min((np.linalg.norm(point[:2] - o) for o in others), default=np.inf)

    # The fingers close on the wall: put the gripper centre a little inside the outer edge.
    candidates = [box.center + s * (radius - 0.008) * axis for s in (1.0, -1.0)]
    point = max(candidates, key=clearance)
    point[2] = box.top - RIM_DEPTH
    return on_object(obj, point - ctx.priv.object_pos(obj)), axis[:2]


def _is_fixture(ctx: Context, name: str) -> bool:
    raw_name = next(o.raw_name for o in ctx.env.objects if name in (o.name, o.raw_name))
    return raw_name in ctx.env.raw.fixtures_dict


def _goal_point(ctx: Context, obj: str, predicate: list[str]) -> tuple[np.ndarray, float]:
    """Where the object's origin goes (xy of the goal, resting height) and the top of the goal.

    ``in``: the centre of the contain region, the object standing on the container's floor.
    ``on``: the centre of the target object, the object resting on the target's top.
    """
    relation, _, where = predicate
    obj_box = object_box(ctx, obj)
    origin_above_bottom = ctx.priv.object_pos(obj)[2] - obj_box.bottom
    if relation == "in":
        container = where[: -len("_contain_region")] if where.endswith("_contain_region") else where
        xy = ctx.priv.site_pos(where)[:2]
        box = object_box(ctx, container)
        return np.r_[xy, box.bottom + origin_above_bottom], box.top
    box = object_box(ctx, where)
    return np.r_[ctx.priv.object_pos(where)[:2], box.top + origin_above_bottom], box.top


def _plan(predicate: list[str]) -> Callable[[Context], list[Phase]]:
    relation, obj, _ = predicate

    def plan(ctx: Context) -> list[Phase]:
        box = object_box(ctx, obj)
        thin_axis, thin_half, _, _ = box.horizontal_axes()
        if 2 * thin_half < HAND_OPENING - 0.01:
            grasp, finger_axis = centre_grasp(ctx, obj), thin_axis
        else:
            grasp, finger_axis = _rim_grasp(ctx, obj)
        goal, goal_top = _goal_point(ctx, obj, predicate)
        # Lift until the object's bottom clears the goal's top (basket rim) with some room, so the
        # level transit that follows passes over it.
        lift = max(0.10, goal_top + TRANSIT_CLEARANCE - box.bottom)
        height = ctx.priv.object_pos(obj)[2] - box.bottom  # origin above the object's bottom
        if relation == "in":
            # Let go once the object's bottom is inside the container, a little above its floor.
            release_above = 0.03
            hover = max(0.06, goal_top + TRANSIT_CLEARANCE - (goal[2] - height))
        else:
            release_above = 0.01
            hover = 0.08
        return [
            SetHeading("orient", lambda c: fingers_along(finger_axis, yaw_of(c.target_rot))),
            *pick(obj, grasp, lift=lift),
            *place(obj, goal, hover=hover, release_above=release_above),
        ]

    return plan


def make_expert(spec: TaskSpec) -> WaypointExpert | None:
    if spec.suite not in SUITES:
        return None
    goal = spec.metadata.get("goal", [])
    if len(goal) != 1 or goal[0][0] not in ("in", "on"):
        return None
    return WaypointExpert(_plan(list(goal[0])), name=spec.name)
