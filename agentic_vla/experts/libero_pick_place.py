"""Scripted experts for libero_object and libero_spatial, planned from the task's BDDL goal.

Every task of both suites has a one-predicate goal: ``['in', obj, '<container>_contain_region']``
(libero_object: grocery item into the basket) or ``['on', obj, target]`` (libero_spatial: a bowl
onto the plate). One planner covers both: pick ``obj``, carry it over the goal, let it go there.
What differs per object comes from its collision box, not from per-task scripts:

- objects narrower than the open hand (8 cm) are grasped in the middle, across their thin side;
- wider ones (the 10.7 cm bowls) are grasped by the rim, one finger inside, at the rim point
  whose fingers and hand keep farthest from the scene's collision geoms (drawers, cabinets);
- an object goes 'in' a container by being let go just inside it, and 'on' a target by being set
  down on it before the fingers open.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from agentic_vla.envs.base import TaskSpec
from agentic_vla.experts.primitives import (
    Context, Phase, SetHeading, WaypointExpert, centre_grasp, fingers_along, object_box, on_object, pick,
    place, scene_boxes, yaw_of,
)

SUITES = ("libero_object", "libero_spatial")
HAND_OPENING = 0.08  # distance between the open finger pads
RIM_DEPTH = 0.015  # how far below a rim the finger tips close
HAND_ABOVE_TIPS = 0.05  # the hand's underside is this far above the finger tips
HAND_HALF_LENGTH = 0.10  # the hand reaches this far either way along the finger axis
TRANSIT_CLEARANCE = 0.04  # gap kept between a carried object and the top of what it passes over


def _rim_grasp(ctx: Context, obj: str) -> tuple[Callable[[Context], np.ndarray], np.ndarray]:
    """Grasp point on the rim of a wide open object (bowl), and the finger axis to use there.

    A bowl may stand in a drawer or next to a cabinet, and the hand is ~20 cm long along its
    finger axis: of the rim points reachable with at most a quarter turn of the wrist, the one
    whose fingers and hand stay farthest from every obstacle at their height is taken.
    """
    box = object_box(ctx, obj)
    grasp_z = box.top - RIM_DEPTH
    radius = float(box.half[:2].max())
    obstacles = scene_boxes(ctx, exclude=[obj])
    finger_level = [b for b in obstacles if b.top > grasp_z + 0.005]
    hand_level = [b for b in obstacles if b.top > grasp_z + HAND_ABOVE_TIPS]
    yaw0 = yaw_of(ctx.target_rot)
    best = None
    for turn in np.deg2rad([0.0, 45.0, -45.0, 90.0]):
        axis = np.array([np.cos(yaw0 + turn), np.sin(yaw0 + turn)])
        for side in (1.0, -1.0):
            # The fingers close on the wall: the gripper centre sits a little inside the outer edge.
            point = box.center[:2] + side * (radius - 0.008) * axis
            fingers = [point + 0.5 * HAND_OPENING * axis * s for s in (1.0, -1.0)]
            hand = [point + t * axis for t in np.linspace(-HAND_HALF_LENGTH, HAND_HALF_LENGTH, 9)]
            score = min([_distance(p, b) for p in fingers for b in finger_level]
                        + [_distance(p, b) for p in hand for b in hand_level], default=np.inf)
            if best is None or score > best[0] + 0.01:  # prefer less wrist turn unless clearly better
                best = (score, point, axis)
    _, point, axis = best
    offset = np.r_[point, grasp_z] - ctx.priv.object_pos(obj)
    return on_object(obj, offset), axis


def _distance(point: np.ndarray, box) -> float:
    """xy distance from a point to a box's footprint (0 inside)."""
    local = box.rot[:2, :2].T @ (point - box.center[:2])
    return float(np.linalg.norm(np.maximum(np.abs(local) - box.half[:2], 0.0)))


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
            release_above, lower_tol = 0.03, 0.01
            hover = max(0.06, goal_top + TRANSIT_CLEARANCE - (goal[2] - height))
        else:
            # 'on' allows 3 cm off centre: set the object down before opening. Dropped from 2 cm,
            # a rim-held bowl slid 2 cm on landing while the fingers opened.
            release_above, lower_tol = 0.003, 0.006
            hover = 0.08
        return [
            SetHeading("orient", lambda c: fingers_along(finger_axis, yaw_of(c.target_rot))),
            *pick(obj, grasp, lift=lift),
            *place(obj, goal, hover=hover, release_above=release_above, lower_tol=lower_tol),
        ]

    return plan


def make_expert(spec: TaskSpec) -> WaypointExpert | None:
    if spec.suite not in SUITES:
        return None
    goal = spec.metadata.get("goal", [])
    if len(goal) != 1 or goal[0][0] not in ("in", "on"):
        return None
    return WaypointExpert(_plan(list(goal[0])), name=spec.name)
